// Words of the study page that depend on a number (no DOM: tests/js/words.test.mjs).

/** `1 try`, `2 tries`: a count with the noun that fits it. */
export function plural(n, one, many) {
  return `${n} ${n === 1 ? one : many}`;
}

/**
 * A wait in words, to the second: `5 minutes`, `1 minute and 30 seconds`, `6 seconds`.
 * A study may give `idle_timeout_minutes` as a fraction (0.1 is 6 seconds), which the
 * page must not show as "0.1 minutes".
 */
export function duration(seconds) {
  const total = Math.max(0, Math.round(seconds));
  const m = Math.floor(total / 60);
  const s = total % 60;
  const parts = [];
  if (m > 0) parts.push(plural(m, "minute", "minutes"));
  if (s > 0 || m === 0) parts.push(plural(s, "second", "seconds"));
  return parts.join(" and ");
}
