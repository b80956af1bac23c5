// /admin/episodes: the study's episodes, filtered and paged; each opens its replay.

import { dash, el, num, shortId, stamp } from "./dom.js";
import { listPage, numCell } from "./table.js";

listPage({
  endpoint: "/admin/api/episodes",
  noun: "episode",
  cells: [
    (e) =>
      el(
        "td",
        {},
        el("a", { href: `/admin/episodes/${encodeURIComponent(e.id)}`, class: "id replay-link", title: e.id }, shortId(e.id)),
      ),
    (e) =>
      el(
        "a",
        { href: `/admin/episodes?participant=${encodeURIComponent(e.participant_id)}`, class: "id", title: e.participant_id },
        shortId(e.participant_id),
      ),
    (e) =>
      el(
        "span",
        { class: "nowrap" },
        `${e.trial_index}${e.attempt ? ` (attempt ${e.attempt})` : ""}`,
        e.practice ? el("span", { class: "tag" }, "practice") : null,
      ),
    (e) => e.condition,
    (e) => e.map_name,
    (e) => (e.model_version === null || e.model_version === undefined ? "\u2013" : `v${e.model_version}`),
    (e) => el("span", { class: "tag" }, e.outcome),
    (e) => stamp(e.started_at),
    (e) => numCell(dash(e.n_steps)),
    (e) => numCell(num(e.user_cost, 1)),
    (e) => numCell(dash(e.n_switches)),
    (e) => numCell(dash(e.n_fights)),
  ],
});
