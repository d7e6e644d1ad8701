// The report's tables: sort by a column (click its title; again for the other order), filter the rows of a
// table with the search box that names it (any cell containing the text), and "view" buttons that show
// an asset in the 3D viewer. A classic script inlined into report.html (works from file://).
(function () {
  "use strict";

  function cellValue(row, k) {
    const cell = row.cells[k];
    if (!cell) return "";
    if (cell.dataset.sort !== undefined) return parseFloat(cell.dataset.sort);
    return cell.textContent.trim().toLowerCase();
  }

  function sortBy(table, k, th) {
    const body = table.tBodies[0];
    const ascending = th.dataset.order !== "asc";
    table.querySelectorAll("th").forEach((h) => { delete h.dataset.order; });
    th.dataset.order = ascending ? "asc" : "desc";
    const rows = Array.from(body.rows);
    rows.sort((a, b) => {
      const x = cellValue(a, k), y = cellValue(b, k);
      const cmp = typeof x === "number" && typeof y === "number" ? x - y : String(x).localeCompare(String(y));
      return ascending ? cmp : -cmp;
    });
    rows.forEach((r) => body.appendChild(r));
  }

  function count(table, box) {
    const rows = Array.from(table.tBodies[0].rows);
    const shown = rows.filter((r) => !r.hidden).length;
    const label = box && box.parentElement.querySelector(".table-count");
    if (label) label.textContent = shown + " of " + rows.length + " rows";
  }

  document.querySelectorAll("table.sortable").forEach((table) => {
    table.querySelectorAll("th[data-column]").forEach((th) => {
      th.addEventListener("click", () => sortBy(table, parseInt(th.dataset.column, 10), th));
    });
  });
  document.querySelectorAll("input.table-filter").forEach((box) => {
    const table = document.getElementById(box.dataset.table);
    if (!table) return;
    box.addEventListener("input", () => {
      const words = box.value.trim().toLowerCase();
      Array.from(table.tBodies[0].rows).forEach((r) => { r.hidden = words && !r.textContent.toLowerCase().includes(words); });
      count(table, box);
    });
    count(table, box);
  });
  document.addEventListener("click", (ev) => {
    const button = ev.target.closest && ev.target.closest("button.view-asset");
    if (!button || !window.reportViewer) return;
    window.reportViewer.showByName(button.dataset.view);
    const viewer = document.getElementById("viewer");
    if (viewer) viewer.scrollIntoView();
  });
})();
