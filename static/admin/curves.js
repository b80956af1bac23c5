// /admin/curves: learning curves per DAgger round and condition (mean user cost and
// fights with 95% intervals as error bars), held-out NLL per model version, and the
// results table (GET /admin/api/results). Charts are uPlot (static/vendor/uplot).

import { getJSON } from "./api.js";
import { dash, el, num, setText, showError } from "./dom.js";

const uPlot = window.uPlot;
const CONDITION_ORDER = ["direct", "timeopt", "prior", "learned"];
const COLOURS = {
  direct: "#5b6470",
  timeopt: "#2f5fb8",
  prior: "#3c8d37",
  learned: "#e8710a",
};
const EXTRA = ["#8e44ad", "#c0392b", "#16a085", "#7f8c8d"];
const HEIGHT = 280;
const charts = [];

function colourOf(name, i) {
  return COLOURS[name] ?? EXTRA[i % EXTRA.length];
}

function legend(items) {
  return el(
    "ul",
    { class: "legend" },
    items.map(([label, colour, dashed]) =>
      el("li", {}, el("span", { class: `swatch-line${dashed ? " dashed" : ""}`, style: `border-color: ${colour}` }), label),
    ),
  );
}

function empty(box, text) {
  box.replaceChildren(el("p", { class: "empty" }, text));
  box.dataset.points = "0";
}

/** Draws each series' [lo, hi] interval at each x as an error bar with caps. */
function errorBars(intervals, colours) {
  return (u) => {
    const ctx = u.ctx;
    const dpr = window.devicePixelRatio || 1;
    ctx.save();
    ctx.lineWidth = 1.6 * dpr;
    intervals.forEach((byX, si) => {
      const s = u.series[si + 1];
      if (!s || !s.show) return;
      ctx.strokeStyle = colours[si];
      byX.forEach((ci, j) => {
        if (!ci) return;
        const x = u.valToPos(u.data[0][j], "x", true);
        const y1 = u.valToPos(ci[0], "y", true);
        const y2 = u.valToPos(ci[1], "y", true);
        const cap = 5 * dpr;
        ctx.beginPath();
        ctx.moveTo(x, y1);
        ctx.lineTo(x, y2);
        ctx.moveTo(x - cap, y1);
        ctx.lineTo(x + cap, y1);
        ctx.moveTo(x - cap, y2);
        ctx.lineTo(x + cap, y2);
        ctx.stroke();
      });
    });
    ctx.restore();
  };
}

function paddedRange(values) {
  const finite = values.filter((v) => typeof v === "number" && Number.isFinite(v));
  if (!finite.length) return [0, 1];
  let lo = Math.min(...finite);
  let hi = Math.max(...finite);
  if (hi - lo < 1e-9) {
    lo -= 0.5;
    hi += 0.5;
  }
  const pad = (hi - lo) * 0.1;
  // counts and costs cannot be negative: no axis below 0 for them
  const floor = finite.every((v) => v >= 0) ? 0 : -Infinity;
  return [Math.max(floor, lo - pad), hi + pad];
}

function makeChart(box, opts, data) {
  box.replaceChildren();
  const width = Math.max(280, box.clientWidth || 480);
  const u = new uPlot({ width, height: HEIGHT, legend: { show: false }, ...opts }, data, box);
  charts.push([u, box]);
  return u;
}

/** Mean ``metric`` per round, one series per condition, x nudged apart per condition
 * so that bars at the same round do not hide each other. */
function roundChart(box, rows, metric, ciKey, yLabel) {
  const usable = rows.filter((r) => typeof r.round === "number" && typeof r[metric] === "number");
  if (!usable.length) {
    empty(box, "No scored episodes yet.");
    return;
  }
  const conditions = [...new Set(usable.map((r) => r.condition))].sort(
    (a, b) => (CONDITION_ORDER.indexOf(a) + 99) % 99 - ((CONDITION_ORDER.indexOf(b) + 99) % 99),
  );
  const rounds = [...new Set(usable.map((r) => r.round))].sort((a, b) => a - b);
  const k = conditions.length;
  const nudge = (i) => (i - (k - 1) / 2) * 0.07;
  const xs = [...new Set(rounds.flatMap((r) => conditions.map((_, i) => r + nudge(i))))].sort((a, b) => a - b);
  const at = new Map(xs.map((x, j) => [x.toFixed(6), j]));
  const series = conditions.map(() => xs.map(() => null));
  const intervals = conditions.map(() => xs.map(() => null));
  const extent = [];
  for (const r of usable) {
    const i = conditions.indexOf(r.condition);
    const j = at.get((r.round + nudge(i)).toFixed(6));
    series[i][j] = r[metric];
    extent.push(r[metric]);
    const ci = r[ciKey];
    if (Array.isArray(ci) && typeof ci[0] === "number" && typeof ci[1] === "number") {
      intervals[i][j] = ci;
      extent.push(ci[0], ci[1]);
    }
  }
  const yRange = paddedRange(extent);
  const chartBox = el("div", {});
  box.replaceChildren(chartBox);
  makeChart(
    chartBox,
    {
      scales: {
        x: { time: false, range: [rounds[0] - 0.5, rounds[rounds.length - 1] + 0.5] },
        y: { range: yRange },
      },
      axes: [
        { label: "DAgger round", splits: () => rounds, values: (_, splits) => splits.map((v) => String(v)) },
        { label: yLabel, size: 60 },
      ],
      series: [
        {},
        ...conditions.map((c, i) => ({
          label: c,
          stroke: colourOf(c, i),
          width: 2,
          spanGaps: true,
          points: { show: true, size: 8, fill: colourOf(c, i) },
        })),
      ],
      hooks: { draw: [errorBars(intervals, conditions.map((c, i) => colourOf(c, i)))] },
    },
    [xs, ...series],
  );
  box.append(legend(conditions.map((c, i) => [c, colourOf(c, i)])));
  box.dataset.series = String(k);
  box.dataset.points = String(usable.length);
}

function nllChart(box, versions) {
  // Learned versions only: a prior version's NLL is of the direct steps under p_me, not
  // of the learned steps, and would zigzag the lines between two different quantities.
  const usable = versions
    .filter((v) => v.kind === "learned")
    .filter((v) => ["heldout_nll", "heldout_nll_active", "train_nll"].some((m) => typeof v[m] === "number"))
    .sort((a, b) => a.version - b.version);
  if (!usable.length) {
    empty(box, "No learned versions with a held-out NLL yet.");
    return;
  }
  const xs = usable.map((v) => v.version);
  const metrics = [
    ["heldout_nll", "held-out NLL of the version", "#e8710a", false],
    ["heldout_nll_active", "NLL of the active version on the same steps", "#2f5fb8", true],
    ["train_nll", "training NLL", "#7a828e", true],
  ];
  const data = metrics.map(([m]) => usable.map((v) => (typeof v[m] === "number" ? v[m] : null)));
  const chartBox = el("div", {});
  box.replaceChildren(chartBox);
  makeChart(
    chartBox,
    {
      scales: { x: { time: false, range: [xs[0] - 0.5, xs[xs.length - 1] + 0.5] }, y: { range: paddedRange(data.flat()) } },
      axes: [
        { label: "model version", splits: () => xs, values: (_, splits) => splits.map((v) => `v${v}`) },
        { label: "nats per step", size: 60 },
      ],
      series: [
        {},
        ...metrics.map(([, label, colour, dashed]) => ({
          label,
          stroke: colour,
          width: 2,
          dash: dashed ? [6, 4] : undefined,
          spanGaps: true,
          points: { show: true, size: 7, fill: colour },
        })),
      ],
    },
    [xs, ...data],
  );
  box.append(legend(metrics.map(([, label, colour, dashed]) => [label, colour, dashed])));
  const rejected = usable.filter((v) => v.status === "rejected").map((v) => `v${v.version}`);
  if (rejected.length) box.append(el("p", { class: "muted small" }, `Rejected (kept to audit): ${rejected.join(", ")}.`));
  box.dataset.series = String(metrics.length);
  box.dataset.points = String(usable.length);
}

function ciText(ci, digits = 1) {
  return Array.isArray(ci) && ci.length === 2 ? `[${num(ci[0], digits)}, ${num(ci[1], digits)}]` : "\u2013";
}

function renderTable(rows) {
  const body = document.querySelector("#results tbody");
  const out = rows.map((r) => {
    const p = r.paired_vs_direct;
    return el(
      "tr",
      {},
      el("td", {}, dash(r.round)),
      el("td", {}, r.condition),
      el("td", { class: "num" }, dash(r.episodes)),
      el("td", { class: "num" }, dash(r.participants)),
      el("td", { class: "small" }, Array.isArray(r.model_versions) ? r.model_versions.map((v) => `v${v}`).join(", ") : dash(r.model_versions)),
      el("td", { class: "num" }, num(r.user_cost_mean, 2)),
      el("td", { class: "small nowrap" }, ciText(r.user_cost_ci95, 2)),
      el("td", { class: "num" }, num(r.fights_mean, 2)),
      el("td", { class: "small nowrap" }, ciText(r.fights_ci95, 2)),
      el("td", { class: "num" }, num(r.inputs_mean, 1)),
      el("td", { class: "num" }, num(r.time_mean, 1)),
      el("td", { class: "num" }, typeof r.success_rate === "number" ? `${(100 * r.success_rate).toFixed(0)}%` : "\u2013"),
      el("td", { class: "small" }, p ? `${num(p.mean, 2)} ${ciText(p.ci95, 2)}, ${p.pairs} pairs` : "\u2013"),
      el("td", { class: "num" }, num(r.heldout_nll, 4)),
      el("td", { class: "num" }, num(r.heldout_nll_active, 4)),
    );
  });
  if (!out.length) out.push(el("tr", {}, el("td", { colspan: 15, class: "muted" }, "No scored episodes yet.")));
  body.replaceChildren(...out);
  document.getElementById("results").dataset.rows = String(rows.length);
}

const includeBots = document.getElementById("include-bots");

async function load() {
  let data;
  document.body.dataset.loaded = "0";
  try {
    data = await getJSON("/admin/api/results", { include_bots: includeBots.checked ? "true" : "false" });
    showError("curves-error", null);
  } catch (err) {
    showError("curves-error", err);
    return;
  }
  const design = data.design;
  setText("curves-design", typeof design === "string" ? `design: ${design}` : design ? `design: ${JSON.stringify(design)}` : "");
  const rows = data.rows ?? [];
  roundChart(document.getElementById("chart-cost"), rows, "user_cost_mean", "user_cost_ci95", "user cost");
  roundChart(document.getElementById("chart-fights"), rows, "fights_mean", "fights_ci95", "fights");
  nllChart(document.getElementById("chart-nll"), data.versions ?? []);
  renderTable(rows);
  document.body.dataset.loaded = "1";
}

const fromUrl = new URLSearchParams(location.search).get("include_bots");
if (fromUrl !== null) includeBots.checked = fromUrl === "true";
includeBots.addEventListener("change", () => {
  const q = new URLSearchParams(location.search);
  q.set("include_bots", includeBots.checked ? "true" : "false");
  history.replaceState(null, "", `${location.pathname}?${q}`);
  charts.length = 0;
  load();
});

window.addEventListener("resize", () => {
  for (const [u, box] of charts) u.setSize({ width: Math.max(280, box.clientWidth || 480), height: HEIGHT });
});

load();
