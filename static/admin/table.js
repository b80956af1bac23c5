// A list page: a filter form, a table of items from a paged JSON endpoint, a pager.
// The filters and the page live in the URL (?status=...&offset=...), so a filtered
// view can be linked to and survives a reload.

import { getJSON } from "./api.js";
import { el, setText, showError } from "./dom.js";

const PAGE_SIZE = 50;

/**
 * @param {object} o
 * @param {string} o.endpoint       e.g. "/admin/api/participants"
 * @param {string} o.noun           "participant" (pluralised with "s")
 * @param {Array<(item: object) => Node|string>} o.cells  one function per column
 * @param {(filters: object) => object} [o.toParams]  filters -> query parameters
 */
export function listPage(o) {
  const form = document.getElementById("filters");
  const table = document.getElementById("list");
  const body = table.querySelector("tbody");
  const pager = document.getElementById("pager");
  const names = [...form.elements].map((e) => e.name).filter(Boolean);
  let offset = 0;

  function readUrl() {
    const q = new URLSearchParams(location.search);
    for (const name of names) form.elements[name].value = q.get(name) ?? "";
    offset = Math.max(0, Number(q.get("offset")) || 0);
  }

  function filters() {
    const out = {};
    for (const name of names) {
      const v = form.elements[name].value.trim();
      if (v !== "") out[name] = v;
    }
    return out;
  }

  function writeUrl() {
    const q = new URLSearchParams(filters());
    if (offset) q.set("offset", String(offset));
    const s = q.toString();
    history.replaceState(null, "", location.pathname + (s ? `?${s}` : ""));
  }

  async function load() {
    writeUrl();
    table.dataset.loaded = "0";
    const f = filters();
    const params = { ...(o.toParams ? o.toParams(f) : f), limit: PAGE_SIZE, offset };
    let data;
    try {
      data = await getJSON(o.endpoint, params);
      showError("list-error", null);
    } catch (err) {
      showError("list-error", err);
      body.replaceChildren();
      pager.replaceChildren();
      return;
    }
    const cols = table.querySelectorAll("thead th").length;
    body.replaceChildren(
      ...(data.items.length
        ? data.items.map((item) => el("tr", {}, o.cells.map((cell) => wrap(cell(item)))))
        : [el("tr", {}, el("td", { colspan: cols, class: "muted" }, `No ${o.noun}s match.`))]),
    );
    table.dataset.total = String(data.total);
    table.dataset.loaded = "1";
    const plural = data.total === 1 ? o.noun : `${o.noun}s`;
    setText("list-count", `${data.total} ${plural}`);
    renderPager(data.total, data.items.length);
  }

  function wrap(cell) {
    if (cell instanceof Node && cell.nodeName === "TD") return cell;
    return el("td", {}, cell);
  }

  function renderPager(total, shown) {
    const first = total ? offset + 1 : 0;
    const last = offset + shown;
    const prev = el("button", { type: "button", class: "secondary", id: "page-prev" }, "\u2190 Previous");
    const next = el("button", { type: "button", class: "secondary", id: "page-next" }, "Next \u2192");
    prev.disabled = offset === 0;
    next.disabled = last >= total;
    prev.addEventListener("click", () => {
      offset = Math.max(0, offset - PAGE_SIZE);
      load();
    });
    next.addEventListener("click", () => {
      offset += PAGE_SIZE;
      load();
    });
    pager.replaceChildren(prev, el("span", { class: "muted" }, `${first}\u2013${last} of ${total}`), next);
  }

  form.addEventListener("submit", (ev) => {
    ev.preventDefault();
    offset = 0;
    load();
  });
  form.addEventListener("reset", () => {
    // after the browser has cleared the fields
    setTimeout(() => {
      offset = 0;
      load();
    });
  });
  readUrl();
  load();
}

/** A cell that is a number, right-aligned. */
export function numCell(text) {
  return el("td", { class: "num" }, text);
}
