// /admin/payments: the payment ledger (GET /admin/api/payments), its totals on top.
// Read only; the filters live in the URL (?platform=...&status=...).

import { getJSON } from "./api.js";
import { dash, el, setText, shortId, showError, stamp } from "./dom.js";

const form = document.getElementById("payment-filters");
const names = ["platform", "environment", "status"];

function usd(cents) {
  if (typeof cents !== "number") return "\u2013";
  const sign = cents < 0 ? "-" : "";
  const abs = Math.abs(cents);
  return `${sign}$${Math.floor(abs / 100)}.${String(abs % 100).padStart(2, "0")}`;
}

function filters() {
  const out = {};
  for (const name of names) {
    const v = form.elements[name].value;
    if (v) out[name] = v;
  }
  return out;
}

function readUrl() {
  const q = new URLSearchParams(location.search);
  for (const name of names) form.elements[name].value = q.get(name) ?? "";
}

function writeUrl() {
  const s = new URLSearchParams(filters()).toString();
  history.replaceState(null, "", location.pathname + (s ? `?${s}` : ""));
}

function renderTiles(data) {
  const t = data.totals ?? {};
  const zero = { rows: 0, amount_cents: 0, fee_cents: 0 };
  const paid = t.paid ?? zero;
  const pending = t.pending ?? zero;
  setText("tile-paid", usd(paid.amount_cents));
  setText("tile-paid-rows", String(paid.rows));
  setText("tile-paid-fees", usd(paid.fee_cents));
  setText("tile-pending", usd(pending.amount_cents));
  setText("tile-pending-rows", String(pending.rows));
  setText("tile-pending-fees", usd(pending.fee_cents));
  const uncertain = data.items.filter((r) => r.uncertain).length;
  setText("tile-uncertain", String(uncertain));
  document.getElementById("tile-uncertain").classList.toggle("warn", uncertain > 0);
  const committed = paid.amount_cents + paid.fee_cents + pending.amount_cents + pending.fee_cents;
  setText("tile-committed", usd(committed));
}

function renderSummary(data) {
  const rows = [];
  for (const [where, byStatus] of Object.entries(data.summary ?? {})) {
    for (const [status, s] of Object.entries(byStatus)) {
      rows.push(
        el(
          "tr",
          {},
          el("td", {}, where),
          el("td", {}, el("span", { class: `tag pay-${status}` }, status)),
          el("td", { class: "num" }, String(s.rows)),
          el("td", { class: "num" }, usd(s.amount_cents)),
          el("td", { class: "num" }, usd(s.fee_cents)),
          el("td", { class: "num" }, usd(s.amount_cents + s.fee_cents)),
        ),
      );
    }
  }
  if (!rows.length) rows.push(el("tr", {}, el("td", { colspan: 6, class: "muted" }, "No payments match.")));
  document.querySelector("#payment-summary tbody").replaceChildren(...rows);
}

function statusCell(r) {
  return el(
    "td",
    { class: "nowrap" },
    el("span", { class: `tag pay-${r.status}` }, r.status),
    r.uncertain ? [" ", el("span", { class: "tag pay-uncertain", title: "sent to be paid, never confirmed: check the platform's dashboard, then `bonus --confirm-paid` or `--resend`" }, "uncertain")] : null,
  );
}

function renderRows(data) {
  const rows = data.items.map((r) =>
    el(
      "tr",
      { dataset: { payment: String(r.id), status: r.status } },
      el("td", {}, `#${r.id}`),
      el(
        "td",
        {},
        el(
          "a",
          { href: `/admin/episodes?participant=${encodeURIComponent(r.participant_id)}`, class: "id", title: r.participant_id },
          shortId(r.participant_id),
        ),
      ),
      el("td", {}, el("span", { class: "id", title: r.worker_pseudonym }, r.worker_pseudonym)),
      el("td", {}, r.assignment_id ? el("span", { class: "id", title: r.assignment_id }, shortId(r.assignment_id)) : el("span", { class: "muted", title: "write scope only" }, "\u2013")),
      el("td", { class: "nowrap" }, `${r.platform}/${r.environment}`),
      el("td", { class: "num" }, usd(r.amount_cents)),
      el("td", { class: "num" }, usd(r.fee_cents)),
      statusCell(r),
      el("td", { class: "num" }, String(r.attempts)),
      el("td", {}, el("span", { class: "id", title: r.token }, r.token.replace(/^assistlab-/, "").slice(0, 10))),
      el("td", { class: "small" }, stamp(r.created_at)),
      el("td", { class: "small" }, stamp(r.sent_at)),
      el("td", { class: "small" }, stamp(r.paid_at)),
      el("td", {}, r.external_id ? el("span", { class: "id", title: r.external_id }, shortId(r.external_id)) : "\u2013"),
      el("td", { class: "reason small" }, dash(r.error)),
    ),
  );
  if (!rows.length) rows.push(el("tr", {}, el("td", { colspan: 15, class: "muted" }, "No payments match.")));
  const table = document.getElementById("payments");
  table.querySelector("tbody").replaceChildren(...rows);
  table.dataset.count = String(data.items.length);
  table.dataset.loaded = "1";
}

async function load() {
  writeUrl();
  const table = document.getElementById("payments");
  table.dataset.loaded = "0";
  try {
    const data = await getJSON("/admin/api/payments", filters());
    showError("payments-error", null);
    const n = data.items.length;
    setText("payments-count", `${n} payment${n === 1 ? "" : "s"}`);
    renderTiles(data);
    renderSummary(data);
    renderRows(data);
  } catch (err) {
    showError("payments-error", err);
  }
}

form.addEventListener("submit", (ev) => {
  ev.preventDefault();
  load();
});
form.addEventListener("reset", () => setTimeout(load));
readUrl();
load();
