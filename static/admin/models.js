// /admin/models: every model version with its metrics (the active ones marked), and the
// trainer's runs with their logs.

import { getJSON } from "./api.js";
import { dash, duration, el, num, setText, showError, stamp } from "./dom.js";

function versionText(v) {
  return v === null || v === undefined ? "\u2013" : `v${v}`;
}

function lambdaText(m) {
  const v = m.lambda_reg ?? m.lambda ?? m.lambda_;
  if (typeof v !== "number") return "\u2013";
  return v === 0 ? "0" : v.toExponential(0);
}

function thetaList(m) {
  let pairs = [];
  const t = m.theta_by_feature;
  if (Array.isArray(t)) pairs = t.map((p) => (Array.isArray(p) ? p : [p.feature, p.theta]));
  else if (t && typeof t === "object") pairs = Object.entries(t);
  else if (Array.isArray(m.features)) pairs = m.features.map((f, i) => [f, m.theta?.[i]]);
  const shown = pairs.filter(([, v]) => typeof v === "number");
  if (!shown.length) return el("span", { class: "muted" }, "\u2013");
  if (shown.every(([, v]) => v === 0)) return el("span", { class: "muted" }, `all 0 (${shown.length})`);
  return el(
    "details",
    {},
    el("summary", {}, `${shown.length} features`),
    el("ul", { class: "theta" }, shown.map(([f, v]) => el("li", {}, el("code", {}, f), ` ${v >= 0 ? "+" : ""}${v.toFixed(3)}`))),
  );
}

function renderVersions(data) {
  const active = data.active ?? {};
  setText(
    "models-active",
    `Serving now: prior ${versionText(active.prior)}, learned ${versionText(active.learned)}` +
      (active.learned === null || active.learned === undefined ? " (the learned condition uses the prior)" : ""),
  );
  const rows = data.items.map((m) => {
    const isActive = active[m.kind] === m.version;
    return el(
      "tr",
      { class: isActive ? "active-version" : "", dataset: { version: String(m.version), kind: m.kind } },
      el("td", {}, `v${m.version} `, isActive ? el("span", { class: "tag active" }, "active") : null),
      el("td", {}, m.kind),
      el("td", {}, el("span", { class: `run-status ${m.status}` }, m.status)),
      el("td", { class: "reason small" }, dash(m.reason ?? m.note)),
      el("td", {}, versionText(m.parent_version)),
      el("td", {}, dash(m.dagger_round)),
      el("td", { class: "num" }, dash(m.n_steps)),
      el("td", { class: "num" }, dash(m.n_episodes)),
      el("td", { class: "num" }, lambdaText(m)),
      el("td", { class: "num" }, num(m.train_nll, 4)),
      el("td", { class: "num" }, num(m.heldout_nll, 4)),
      el("td", { class: "num" }, num(m.heldout_nll_active, 4)),
      el("td", { class: "num" }, num(m.fit_seconds, 1)),
      el("td", { class: "small" }, dash(m.code_version)),
      el("td", { class: "small" }, stamp(m.created_at)),
      el("td", {}, thetaList(m)),
    );
  });
  document.querySelector("#versions tbody").replaceChildren(...rows);
  document.getElementById("versions").dataset.count = String(rows.length);
}

function renderRuns(data) {
  const rows = data.items.map((r) =>
    el(
      "tr",
      { dataset: { run: String(r.id) } },
      el("td", {}, `#${r.id}`),
      el("td", {}, el("span", { class: `run-status ${r.status}` }, r.status)),
      el("td", {}, r.trigger),
      el("td", { class: "small" }, dash(r.requested_by)),
      el("td", { class: "small" }, stamp(r.requested_at)),
      el("td", { class: "small" }, duration(r.started_at, r.ended_at)),
      el(
        "td",
        { class: "small" },
        [
          r.model_version !== null && r.model_version !== undefined ? `learned v${r.model_version}` : null,
          r.prior_version !== null && r.prior_version !== undefined ? `prior v${r.prior_version}` : null,
        ]
          .filter(Boolean)
          .join(", ") || "\u2013",
      ),
      el("td", { class: "num" }, dash(r.n_steps)),
      el("td", { class: "num" }, dash(r.n_episodes)),
      el("td", { class: "reason small" }, dash(r.reason)),
      el("td", {}, r.log ? el("details", {}, el("summary", {}, "log"), el("pre", {}, r.log)) : "\u2013"),
    ),
  );
  if (!rows.length) rows.push(el("tr", {}, el("td", { colspan: 11, class: "muted" }, "The trainer has not run yet.")));
  document.querySelector("#runs tbody").replaceChildren(...rows);
}

async function load() {
  try {
    const [models, runs] = await Promise.all([
      getJSON("/admin/api/models"),
      getJSON("/admin/api/trainer/runs", { limit: 50 }),
    ]);
    showError("models-error", null);
    renderVersions(models);
    renderRuns(runs);
  } catch (err) {
    showError("models-error", err);
  }
}

load();
