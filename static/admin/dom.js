// Small DOM and formatting helpers of the console's pages. Text always goes in as text
// (never innerHTML), so ids and names from the database cannot inject markup.

/** el("td", {class: "num"}, "12") -> <td class="num">12</td>; children may be nodes. */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "dataset") Object.assign(node.dataset, v);
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    // a style attribute would be inline style, which the content security policy
    // refuses; the same declarations through the CSSOM are allowed
    else if (k === "style") node.style.cssText = String(v);
    else node.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of children.flat()) {
    if (c === undefined || c === null || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

export function setText(id, text) {
  const node = document.getElementById(id);
  if (node) node.textContent = text;
}

export function showError(id, err) {
  const node = document.getElementById(id);
  if (!node) return;
  if (!err) {
    node.hidden = true;
    node.textContent = "";
    return;
  }
  node.hidden = false;
  node.textContent = err.message ?? String(err);
}

/** A number with `digits` decimals, or an en dash for null. */
export function num(value, digits = 2) {
  if (value === null || value === undefined || Number.isNaN(value)) return "\u2013";
  if (typeof value !== "number") return String(value);
  return value.toFixed(digits);
}

export function dash(value) {
  return value === null || value === undefined || value === "" ? "\u2013" : String(value);
}

/** "2024-05-01 14:03:22" in the browser's time zone, from an ISO string. */
export function when(iso) {
  if (!iso) return "\u2013";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return String(iso);
  const pad = (n) => String(n).padStart(2, "0");
  return (
    `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} ` +
    `${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`
  );
}

/** A time stamp for a table cell: "12-15 07:57" this year (with the year otherwise),
 * the full time to the second in its tooltip. */
export function stamp(iso) {
  if (!iso) return "\u2013";
  const full = when(iso);
  const d = new Date(iso);
  const short = d.getFullYear() === new Date().getFullYear() ? full.slice(5, 16) : full.slice(0, 16);
  return el("span", { class: "nowrap", title: full }, short);
}

/** "12 s ago", "3 min ago", "2 h ago" relative to `now` (ISO strings or Dates). */
export function ago(iso, now = new Date()) {
  if (!iso) return "\u2013";
  const s = (new Date(now).getTime() - new Date(iso).getTime()) / 1000;
  if (!Number.isFinite(s)) return "\u2013";
  if (s < 1) return "just now";
  if (s < 90) return `${Math.round(s)} s ago`;
  if (s < 5400) return `${Math.round(s / 60)} min ago`;
  if (s < 172800) return `${Math.round(s / 3600)} h ago`;
  return `${Math.round(s / 86400)} days ago`;
}

/** The seconds between two ISO times, as "4.2 s" / "3 min". */
export function duration(fromIso, toIso) {
  if (!fromIso || !toIso) return "\u2013";
  const s = (new Date(toIso).getTime() - new Date(fromIso).getTime()) / 1000;
  if (!Number.isFinite(s)) return "\u2013";
  return s < 120 ? `${s.toFixed(1)} s` : `${Math.round(s / 60)} min`;
}

export function shortId(id) {
  return id ? String(id).slice(0, 8) : "\u2013";
}
