// /admin: who is playing now, and the study's counters; refreshed every 2 s.

import { getJSON, postJSON } from "./api.js";
import { ago, dash, duration, el, setText, shortId, showError, when } from "./dom.js";

const REFRESH_MS = 2000;
const root = document.getElementById("live-tiles");
let refreshes = 0;
let timer = null;

function version(v) {
  return v === null || v === undefined ? "none" : `v${v}`;
}

function trialText(p) {
  const n = p.trials ?? "?";
  const i = typeof p.trial === "number" ? p.trial + 1 : "?";
  return `${i} / ${n}`;
}

function renderPlaying(playing, now) {
  const body = document.querySelector("#playing tbody");
  const rows = playing.map((p) =>
    el(
      "tr",
      { dataset: { participant: p.participant } },
      el(
        "td",
        {},
        el(
          "a",
          { href: `/admin/episodes?participant=${encodeURIComponent(p.participant)}`, class: "id", title: p.participant },
          shortId(p.participant),
        ),
      ),
      el("td", {}, dash(p.condition)),
      el(
        "td",
        {},
        trialText(p),
        // the space stands between the two, not inside the tag: a tag's leading space is
        // not rendered (innerText read "1 / 3practice", and a test failed on it)
        p.practice ? " " : null,
        p.practice ? el("span", { class: "tag" }, "practice") : null,
      ),
      el("td", {}, dash(p.map)),
      el(
        "td",
        { class: "num" },
        p.episode
          ? el("a", { href: `/admin/episodes/${encodeURIComponent(p.episode)}`, title: "replay so far" }, String(p.n_steps ?? 0))
          : String(p.n_steps ?? 0),
      ),
      el("td", { title: when(p.last_key_at) }, p.last_key_at ? ago(p.last_key_at, now) : "no key yet"),
    ),
  );
  if (!rows.length) rows.push(el("tr", {}, el("td", { colspan: 6, class: "muted" }, "Nobody is playing right now.")));
  body.replaceChildren(...rows);
  document.getElementById("playing").dataset.count = String(playing.length);
}

function renderStatus(counts) {
  const list = document.getElementById("by-status");
  const entries = Object.entries(counts ?? {}).filter(([, n]) => n > 0);
  list.replaceChildren(
    ...(entries.length
      ? entries.map(([status, n]) => el("li", { dataset: { status } }, `${status} `, el("b", {}, String(n))))
      : [el("li", { class: "muted" }, "no participants yet")]),
  );
}

function renderRun(run) {
  const box = document.getElementById("last-run");
  if (!run) {
    box.replaceChildren(el("p", { class: "muted" }, "The trainer has not run yet."));
    return;
  }
  const versions = [
    run.model_version !== null && run.model_version !== undefined ? `learned v${run.model_version}` : null,
    run.prior_version !== null && run.prior_version !== undefined ? `prior v${run.prior_version}` : null,
  ].filter(Boolean);
  box.replaceChildren(
    el(
      "p",
      {},
      `Run #${run.id}: `,
      el("span", { class: `run-status ${run.status}` }, run.status),
      ` (${run.trigger}${run.requested_by ? `, by ${run.requested_by}` : ""})`,
    ),
    el(
      "p",
      { class: "muted small" },
      `requested ${ago(run.requested_at)}`,
      run.ended_at ? `, took ${duration(run.started_at, run.ended_at)}` : "",
      versions.length ? `; stored ${versions.join(", ")}` : "",
    ),
    run.reason ? el("p", { class: "small" }, run.reason) : null,
  );
}

async function refresh() {
  clearTimeout(timer);
  try {
    const s = await getJSON("/admin/api/summary");
    showError("live-error", null);
    const now = s.now ? new Date(s.now) : new Date();
    setText("tile-playing", String(s.playing.length));
    setText("tile-keys", (s.keys_per_s ?? 0).toFixed(1));
    setText("tile-running", String(s.episodes?.running ?? 0));
    setText("tile-ended", String(s.episodes?.ended ?? 0));
    setText("tile-prior", version(s.active_versions?.prior));
    setText("tile-learned", version(s.active_versions?.learned));
    renderPlaying(s.playing, now);
    renderStatus(s.participants_by_status);
    renderRun(s.last_run);
    refreshes += 1;
    root.dataset.refreshes = String(refreshes);
    setText("live-updated", `updated ${when(now.toISOString()).slice(11)}, every ${REFRESH_MS / 1000} s`);
  } catch (err) {
    showError("live-error", err);
  }
  timer = setTimeout(refresh, REFRESH_MS);
}

const fit = document.getElementById("fit-now");
fit.addEventListener("click", async () => {
  fit.disabled = true;
  setText("fit-result", "Asking the trainer\u2026");
  try {
    const r = await postJSON("/admin/api/train");
    setText("fit-result", `Run #${r.run} is ${r.status}: the trainer picks it up within seconds.`);
    document.getElementById("fit-result").dataset.run = String(r.run);
  } catch (err) {
    setText("fit-result", `Not asked: ${err.message}`);
  } finally {
    fit.disabled = false;
    refresh();
  }
});

refresh();
