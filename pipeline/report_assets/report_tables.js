// The report's asset table, paged: its rows are data files beside the page (rows_NNNN.js, loaded through
// ShapeFlowData when their page is shown), so that the page keeps its size at any catalog size. Sort by a
// column (click its title; again for the other order) and filter (any cell containing the text) work on
// every row: they load the pages not yet loaded, then show the first page of the result. A row's "view"
// button shows its asset in the 3D viewer. A classic script inlined into report.html (works from file://).
//
// For tests: window.reportTable {ready (a Promise), page(), pages(), show(page), sort(column), filter(text)},
// each action a Promise that resolves once the rows are drawn.
(function () {
  "use strict";
  const data = window.ShapeFlowData;
  const cfg = data && data.config.rows;
  const table = document.getElementById("asset-table");
  if (!cfg || !table) return;
  const body = table.tBodies[0];
  const tools = table.previousElementSibling;
  const box = tools.querySelector("input.table-filter");
  const label = tools.querySelector(".table-count");
  const prev = tools.querySelector(".table-prev");
  const next = tools.querySelector(".table-next");
  const filePages = Math.ceil(cfg.count / cfg.per_page);

  let result = null;  // null: every row in its own order, read a file page at a time; else the rows shown
  let page = 0;
  let sortState = null;  // {column, ascending}
  let words = "";
  let drawn = Promise.resolve();

  function filePage(k) { return data.load("rows_" + data.pad(k)).then((d) => d.rows); }
  function allRows() {
    const pages = [];
    for (let k = 0; k < filePages; k++) pages.push(filePage(k));
    return Promise.all(pages).then((p) => [].concat.apply([], p));
  }
  function total() { return result ? result.length : cfg.count; }
  function pages() { return Math.max(1, Math.ceil(total() / cfg.per_page)); }

  function rowElement(r) {
    const tr = document.createElement("tr");
    r.cells.forEach(([text, sort]) => {
      const td = document.createElement("td");
      td.textContent = text;
      if (sort !== null) { td.className = "num"; td.dataset.sort = sort; }
      tr.appendChild(td);
    });
    const links = document.createElement("td");
    r.files.forEach(([kind, href], k) => {
      if (k) links.appendChild(document.createTextNode(" "));
      const a = document.createElement("a");
      a.href = href;
      a.textContent = kind;
      links.appendChild(a);
    });
    tr.appendChild(links);
    const cell = document.createElement("td");
    if (r.view !== null && r.view !== undefined) {
      const button = document.createElement("button");
      button.type = "button";
      button.className = "view-asset";
      button.dataset.view = r.name;
      button.dataset.viewIndex = r.view;
      button.textContent = "view";
      cell.appendChild(button);
    }
    tr.appendChild(cell);
    return tr;
  }

  let ticket = 0;  // the last page asked for: a slower load of an earlier one does not replace it
  function draw(k) {
    const mine = ++ticket;
    const at = Math.min(Math.max(0, k), pages() - 1);
    page = at;
    const rows = result ? Promise.resolve(result.slice(at * cfg.per_page, (at + 1) * cfg.per_page))
                        : filePage(at);
    drawn = rows.then((shown) => {
      if (mine !== ticket) return;
      body.textContent = "";
      shown.forEach((r) => body.appendChild(rowElement(r)));
      const first = total() ? at * cfg.per_page + 1 : 0;
      const last = at * cfg.per_page + shown.length;
      label.textContent = "rows " + first + "-" + last + " of " + total()
        + (result && total() !== cfg.count ? " (filtered from " + cfg.count + ")" : "")
        + "; page " + (at + 1) + " of " + pages();
      prev.disabled = at === 0;
      next.disabled = at >= pages() - 1;
    }).catch((err) => { label.textContent = err.message; console.error("report table: " + err.message); });
    return drawn;
  }

  function compare(column, ascending) {
    return (a, b) => {
      const [xt, xs] = a.cells[column], [yt, ys] = b.cells[column];
      const cmp = xs !== null && ys !== null ? xs - ys : xt.toLowerCase().localeCompare(yt.toLowerCase());
      return ascending ? cmp : -cmp;
    };
  }

  function refresh() {  // the result of the filter and the sort over every row, from its first page
    if (!words && !sortState) { result = null; return draw(0); }
    label.textContent = "loading every row...";
    return allRows().then((rows) => {
      let out = words ? rows.filter((r) => (r.name + " " + r.cells.map((c) => c[0]).join(" ")).toLowerCase()
        .includes(words)) : rows.slice();
      if (sortState) out.sort(compare(sortState.column, sortState.ascending));
      result = out;
      return draw(0);
    });
  }

  function sort(column) {
    const ascending = !(sortState && sortState.column === column && sortState.ascending);
    sortState = { column: column, ascending: ascending };
    table.querySelectorAll("th").forEach((h) => { delete h.dataset.order; });
    const th = table.querySelector('th[data-column="' + column + '"]');
    if (th) th.dataset.order = ascending ? "asc" : "desc";
    return refresh();
  }

  function filter(text) {
    words = String(text).trim().toLowerCase();
    if (box.value !== text) box.value = text;
    return refresh();
  }

  table.querySelectorAll("th[data-column]").forEach((th) => {
    th.addEventListener("click", () => sort(parseInt(th.dataset.column, 10)));
  });
  let timer = null;
  box.addEventListener("input", () => { clearTimeout(timer); timer = setTimeout(() => filter(box.value), 200); });
  prev.addEventListener("click", () => draw(page - 1));
  next.addEventListener("click", () => draw(page + 1));
  document.addEventListener("click", (ev) => {
    const button = ev.target.closest && ev.target.closest("button.view-asset");
    if (!button || !window.reportViewer) return;
    window.reportViewer.show(parseInt(button.dataset.viewIndex, 10));
    const viewer = document.getElementById("viewer");
    if (viewer) viewer.scrollIntoView();
  });

  window.reportTable = {
    ready: draw(0),
    page: () => page,
    pages: pages,
    show: (k) => draw(k),
    sort: sort,
    filter: filter,
  };
})();
