// The report's data loader, inlined into report.html before the table and the viewer. The asset table's
// rows and the viewer's meshes and views are files in the data folder beside the page (report_data/),
// each a classic script that calls ShapeFlowData.put(name, data): a page opened from file:// may load a
// sibling <script src> (Chromium refuses it a fetch() or an XHR), so this is how it reads them, one file
// when it is first needed.
//
//   ShapeFlowData.config      the page's settings (#report-config): {data, rows, viewer}
//   ShapeFlowData.load(name)  a Promise of what the file `name` ("rows_0003") put; each file loads once
//   ShapeFlowData.loaded()    the names of the files loaded so far (for tests)
window.ShapeFlowData = (function () {
  "use strict";
  const configEl = document.getElementById("report-config");
  const config = configEl ? JSON.parse(configEl.textContent) : {};
  const values = new Map();
  const pending = new Map();

  function put(name, value) { values.set(name, value); }

  function load(name) {
    if (pending.has(name)) return pending.get(name);
    const file = config.data + name + ".js";
    const promise = new Promise((resolve, reject) => {
      const script = document.createElement("script");
      script.src = file;
      script.onload = () => {
        script.remove();
        if (values.has(name)) resolve(values.get(name));
        else reject(new Error(file + " holds no data for " + name + " (rerun `shapeflow report`)"));
      };
      script.onerror = () => {
        script.remove();
        pending.delete(name);  // a later call tries again
        reject(new Error(file + " could not be loaded (missing beside the page? rerun `shapeflow report`)"));
      };
      document.head.appendChild(script);
    });
    pending.set(name, promise);
    return promise;
  }

  function pad(k) { return String(k).padStart(4, "0"); }

  return { config: config, put: put, load: load, pad: pad, loaded: () => Array.from(values.keys()) };
})();
