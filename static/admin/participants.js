// /admin/participants: every participant of the study, filtered and paged.

import { dash, el, num, shortId, stamp } from "./dom.js";
import { listPage, numCell } from "./table.js";

/** "152 / 240": the round trip's median and 95th percentile in ms, or a dash. */
function rttCell(p) {
  if (p.rtt_median_ms === null || p.rtt_median_ms === undefined) return numCell("\u2013");
  const td = numCell(`${num(p.rtt_median_ms, 0)} / ${num(p.rtt_p95_ms, 0)}`);
  td.classList.add("nowrap");
  td.title = "round trip, ms: median / 95th percentile";
  return td;
}

/** "12%", or a dash. */
function share(value) {
  return value === null || value === undefined ? "\u2013" : `${num(100 * value, 0)}%`;
}

/** A date input's day as the start (or the end) of that day in the browser's zone. */
function dayBound(day, end) {
  if (!day) return undefined;
  const d = new Date(`${day}T00:00:00`);
  if (end) d.setDate(d.getDate() + 1);
  return d.toISOString();
}

listPage({
  endpoint: "/admin/api/participants",
  noun: "participant",
  toParams: (f) => ({
    ...f,
    created_since: dayBound(f.created_since, false),
    created_until: dayBound(f.created_until, true),
  }),
  cells: [
    (p) =>
      el(
        "td",
        {},
        el(
          "a",
          { href: `/admin/episodes?participant=${encodeURIComponent(p.id)}`, class: "id", title: p.id },
          shortId(p.id),
        ),
      ),
    (p) => p.platform,
    (p) => el("span", { class: "id", title: p.worker_pseudonym }, dash(p.worker_pseudonym)),
    (p) => dash(p.condition),
    (p) => el("span", { class: "tag" }, p.status),
    (p) => stamp(p.created_at),
    (p) => stamp(p.started_at),
    (p) => stamp(p.completed_at),
    (p) => stamp(p.submitted_at),
    (p) =>
      el(
        "td",
        { class: "num" },
        el("a", { href: `/admin/episodes?participant=${encodeURIComponent(p.id)}` }, String(p.episodes ?? 0)),
      ),
    (p) => numCell(num(p.user_cost, 1)),
    // what the participant's page measured (docs/console.md): a dash when it said nothing
    (p) => rttCell(p),
    (p) => numCell(share(p.typed_ahead_share)),
  ],
});
