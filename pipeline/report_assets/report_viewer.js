// The report's interactive 3D viewer. A classic script (works from file://), run after
// three_bundle.min.js has defined globalThis.ShapeFlowThree and report_loader.js ShapeFlowData. What
// pipeline/report/viewer.py writes is in the data folder beside the page, loaded when a view is shown:
// the views, VIEWS_PER_PAGE to an index page (views_NNNN.js: layers over meshes, an asset over its target,
// a shape beside a template, a file; each naming the mesh bundles it needs) and the meshes (meshes_NNNN.js:
// typed arrays in base64; an asset shares its template's faces and canonical colours). The view list shows
// one index page at a time (the arrows page through it).
//
// For tests and debugging it exposes:
//   window.viewerReady            true once the first frame of the first view has been drawn
//   window.viewerStats()          {nonBackground, total, width, height, view, colour, overlay} via gl.readPixels
//   window.reportViewer           {count, current(), show(i), showByName(name), setColour("canonical"|"labels"),
//                                  setOverlay(bool), listPage(k)}: the same paths as the controls; each
//                                  action a Promise that resolves once the view is drawn
(function () {
  "use strict";
  window.viewerReady = false;
  const BACKGROUND = 0xf3f4f6;  // must match .viewer-canvas background in report.css
  // Part-label colours (matplotlib's tab10), cycled; -1 (unlabelled) is light grey.
  const PALETTE = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
                   [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207]];
  const UNLABELLED = [205, 208, 214];

  const root = document.getElementById("viewer");
  const source = window.ShapeFlowData;
  const config = source && source.config.viewer;
  if (!root || !config) return;  // the page has no viewer
  const status = root.querySelector(".viewer-status");
  const select = root.querySelector(".viewer-select");
  const colourSelect = root.querySelector(".viewer-colour");
  const overlayBox = root.querySelector(".viewer-overlay");
  const flat = root.querySelector(".viewer-flat");
  const prevPage = root.querySelector(".viewer-prev");
  const nextPage = root.querySelector(".viewer-next");
  const pageLabel = root.querySelector(".viewer-page");
  const holder = root.querySelector(".viewer-canvas");
  const info = root.querySelector(".viewer-info");
  const legend = root.querySelector(".viewer-legend");

  function setStatus(text) { if (status) status.textContent = text; }

  function decode(b64, Type) {
    const bin = atob(b64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  }

  // Vertex colours are stored as sRGB bytes; three.js lights in linear space, so convert once.
  const SRGB_TO_LINEAR = new Float32Array(256);
  for (let i = 0; i < 256; i++) {
    const c = i / 255;
    SRGB_TO_LINEAR[i] = c <= 0.04045 ? c / 12.92 : Math.pow((c + 0.055) / 1.055, 2.4);
  }

  const meshes = new Map();  // mesh index -> its arrays in base64, from the bundles loaded so far
  const count = config.count;
  const perPage = config.per_page;
  const listPages = Math.ceil(count / perPage);
  const labelNames = config.label_names || [];
  if (count === 0) { setStatus("Nothing to show."); return; }

  function viewPage(k) { return source.load("views_" + source.pad(k)).then((d) => d.views); }
  function bundle(k) {
    return source.load("meshes_" + source.pad(k)).then((d) => {
      Object.keys(d.meshes).forEach((i) => { if (!meshes.has(+i)) meshes.set(+i, d.meshes[i]); });
    });
  }
  function loadView(i) {  // a Promise of view i, once every mesh it draws is loaded
    if (!(i >= 0 && i < count)) return Promise.reject(new RangeError("no view " + i));
    return viewPage(Math.floor(i / perPage)).then((page) => {
      const view = page[i % perPage];
      return Promise.all(view.files.map(bundle)).then(() => view);
    });
  }

  const T = globalThis.ShapeFlowThree;
  if (!T) { console.error("report viewer: the bundled three.js did not load"); return; }

  let renderer;
  try {
    renderer = new T.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (err) {
    // Not an error of the page: the browser has no WebGL. Say so where the viewer would be.
    setStatus("This browser cannot create a WebGL context, so the 3D viewer is off (" + err.message + ").");
    console.warn("report viewer: no WebGL", err);
    return;
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(BACKGROUND, 1);
  holder.appendChild(renderer.domElement);

  const scene = new T.Scene();
  scene.background = new T.Color(BACKGROUND);
  const camera = new T.PerspectiveCamera(40, 1, 0.001, 1000);
  // Mostly ambient light: the vertex colours carry the information (canonical coordinates, labels), so
  // shading should show the shape without washing the colours out.
  scene.add(new T.AmbientLight(0xffffff, 1.0));
  const headLight = new T.DirectionalLight(0xffffff, 1.4);
  headLight.position.set(0.3, 0.6, 1.0);
  camera.add(headLight);  // a light that moves with the camera keeps the visible side lit while orbiting
  scene.add(camera);
  const controls = new T.OrbitControls(camera, renderer.domElement);
  controls.enableDamping = false;  // render on demand: no animation loop needed

  const cache = new Map();
  function arrays(i) {  // the decoded arrays of mesh i (shared faces and colours resolved)
    if (cache.has(i)) return cache.get(i);
    const m = meshes.get(i);
    const out = {
      positions: m.positions_of !== undefined ? arrays(m.positions_of).positions : decode(m.positions, Float32Array),
      faces: m.faces_of !== undefined ? arrays(m.faces_of).faces : (m.faces ? decode(m.faces, Uint32Array) : null),
      colors: m.colors_of !== undefined ? arrays(m.colors_of).colors : decode(m.colors, Uint8Array),
      labels: m.labels ? decode(m.labels, Int16Array) : null,
      n_vertices: m.n_vertices, n_faces: m.n_faces, note: m.note || "",
    };
    cache.set(i, out);
    return out;
  }

  function vertexColours(a, labels, mode) {
    const n = a.positions.length / 3;
    const out = new Float32Array(n * 3);
    for (let v = 0; v < n; v++) {
      let rgb;
      if (mode === "labels" && labels) {
        const l = labels[v];
        rgb = l < 0 ? UNLABELLED : PALETTE[l % PALETTE.length];
      } else if (mode === "labels") {
        rgb = UNLABELLED;
      } else {
        rgb = [a.colors[3 * v], a.colors[3 * v + 1], a.colors[3 * v + 2]];
      }
      for (let c = 0; c < 3; c++) out[3 * v + c] = SRGB_TO_LINEAR[rgb[c]];
    }
    return out;
  }

  function buildLayer(layer, mode, overlay) {
    const a = arrays(layer.mesh);
    const geometry = new T.BufferGeometry();
    geometry.setAttribute("position", new T.BufferAttribute(a.positions, 3));
    const isOverlay = layer.role === "overlay";
    const labels = a.labels;
    geometry.setAttribute("color", new T.BufferAttribute(vertexColours(a, labels, isOverlay ? "canonical" : mode), 3));
    let object;
    if (a.faces) {
      geometry.setIndex(new T.BufferAttribute(a.faces, 1));
      geometry.computeVertexNormals();
      const material = isOverlay
        ? new T.MeshStandardMaterial({ color: 0x7a8494, transparent: true, opacity: 0.35, depthWrite: false,
                                       side: T.DoubleSide, roughness: 0.9, metalness: 0.0 })
        : new T.MeshStandardMaterial({ vertexColors: true, side: T.DoubleSide, roughness: 0.8, metalness: 0.0,
                                       flatShading: Boolean(flat && flat.checked) });
      object = new T.Mesh(geometry, material);
    } else {
      geometry.computeBoundingSphere();
      const size = geometry.boundingSphere.radius / Math.max(40, Math.sqrt(a.positions.length / 3));
      object = new T.Points(geometry, new T.PointsMaterial({ vertexColors: true, size: size }));
    }
    if (layer.offset) object.position.set(layer.offset[0], layer.offset[1], layer.offset[2]);
    object.visible = !isOverlay || overlay;
    if (isOverlay) object.renderOrder = 1;
    return object;
  }

  function fitCamera(objects) {
    // The bounding box of what is visible (positions plus each layer's offset), by hand: the bundle keeps
    // only the three.js names the viewer needs.
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    objects.forEach((o) => {
      if (!o.visible) return;
      const p = o.geometry.attributes.position.array, off = [o.position.x, o.position.y, o.position.z];
      for (let i = 0; i < p.length; i += 3) {
        for (let c = 0; c < 3; c++) {
          lo[c] = Math.min(lo[c], p[i + c] + off[c]);
          hi[c] = Math.max(hi[c], p[i + c] + off[c]);
        }
      }
    });
    const center = new T.Vector3((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2);
    const radius = Math.max(Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2, 1e-6);
    const distance = radius / Math.sin((camera.fov * Math.PI) / 360) * 1.15;
    const dir = new T.Vector3(0.35, 0.45, 1.3).normalize();
    camera.position.copy(center).addScaledVector(dir, distance);
    camera.near = distance / 100;
    camera.far = distance * 100;
    camera.updateProjectionMatrix();
    controls.target.copy(center);
    controls.update();
  }

  function resize() {
    const w = Math.max(holder.clientWidth, 1);
    const h = Math.max(holder.clientHeight, 1);
    renderer.setSize(w, h, true);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
  }

  function render() { renderer.render(scene, camera); }

  let objects = [];
  let currentIndex = -1;
  const state = { colour: colourSelect ? colourSelect.value : "canonical", overlay: overlayBox ? overlayBox.checked : true };

  function showLegend(view) {
    if (!legend) return;
    legend.textContent = "";
    if (state.colour !== "labels") return;
    const used = new Set();
    view.layers.forEach((layer) => {
      const a = arrays(layer.mesh);
      const labels = a.labels;
      if (labels && layer.role !== "overlay") labels.forEach((l) => used.add(l));
    });
    Array.from(used).sort((x, y) => x - y).forEach((l) => {
      const rgb = l < 0 ? UNLABELLED : PALETTE[l % PALETTE.length];
      const item = document.createElement("span");
      item.className = "legend-item";
      item.innerHTML = '<span class="swatch" style="background:rgb(' + rgb.join(",") + ')"></span>';
      item.appendChild(document.createTextNode(l < 0 ? "unlabelled" : (labelNames[l] || "label " + l)));
      legend.appendChild(item);
    });
  }

  let shownPage = -1;
  function listPage(k) {  // the view list shows index page k (the views it names)
    k = Math.min(Math.max(0, k), listPages - 1);
    return viewPage(k).then((page) => {
      if (select) {
        select.textContent = "";
        page.forEach((v, j) => {
          const option = document.createElement("option");
          option.value = String(k * perPage + j);
          option.textContent = v.name + " [" + v.kind + "]";
          select.appendChild(option);
        });
        select.value = String(currentIndex);
      }
      shownPage = k;
      if (pageLabel) {
        pageLabel.textContent = " views " + (k * perPage + 1) + "-" + (k * perPage + page.length) + " of " + count + " ";
      }
      if (prevPage) prevPage.disabled = k === 0;
      if (nextPage) nextPage.disabled = k >= listPages - 1;
    });
  }

  let wanted = 0;  // the last view asked for: a slower load of an earlier one does not replace it
  function show(index, keepCamera) {
    const ticket = ++wanted;
    setStatus("Loading view " + (index + 1) + " of " + count + "...");
    return loadView(index).then((view) => {
      if (ticket !== wanted) return;
      draw(index, view, keepCamera);
      const k = Math.floor(index / perPage);
      setStatus("Drag to rotate, scroll to zoom, right-drag to pan.");
      return k === shownPage ? undefined : listPage(k);
    }).catch((err) => {
      setStatus("This view could not be loaded: " + err.message);
      console.error("report viewer: " + err.message);
    });
  }

  function draw(index, view, keepCamera) {
    objects.forEach((o) => { scene.remove(o); o.geometry.dispose(); o.material.dispose(); });
    objects = view.layers.map((layer) => buildLayer(layer, state.colour, state.overlay));
    objects.forEach((o) => scene.add(o));
    currentIndex = index;
    if (!keepCamera) fitCamera(objects);
    resize();
    render();
    if (select && select.value !== String(index)) select.value = String(index);
    if (info) {
      const a = arrays(view.layers[0].mesh);
      const kind = a.faces ? a.n_faces + " faces" : "point cloud";
      const note = view.note || a.note;
      info.textContent = view.name + ": " + a.n_vertices + " vertices, " + kind + (note ? " (" + note + ")" : "")
        + (view.info ? ". " + view.info : "");
    }
    showLegend(view);
  }

  function stats() {
    const gl = renderer.getContext();
    const w = gl.drawingBufferWidth;
    const h = gl.drawingBufferHeight;
    const px = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    const br = (BACKGROUND >> 16) & 255, bg = (BACKGROUND >> 8) & 255, bb = BACKGROUND & 255;
    let count = 0;
    for (let i = 0; i < px.length; i += 4) {
      if (Math.abs(px[i] - br) + Math.abs(px[i + 1] - bg) + Math.abs(px[i + 2] - bb) > 6) count++;
    }
    return { nonBackground: count, total: w * h, width: w, height: h, view: currentIndex,
             colour: state.colour, overlay: state.overlay };
  }

  function setColour(mode) {
    state.colour = mode;
    if (colourSelect) colourSelect.value = mode;
    return show(currentIndex, true);
  }

  function setOverlay(on) {
    state.overlay = Boolean(on);
    if (overlayBox) overlayBox.checked = state.overlay;
    return show(currentIndex, true);
  }

  function showByName(name) {  // looks through the index pages in order, loading those not yet loaded
    function look(k) {
      if (k >= listPages) return Promise.reject(new RangeError("no view named " + name));
      return viewPage(k).then((page) => {
        const j = page.findIndex((v) => v.name === name);
        return j < 0 ? look(k + 1) : show(k * perPage + j);
      });
    }
    return look(0);
  }

  if (select) select.addEventListener("change", () => show(parseInt(select.value, 10)));
  if (prevPage) prevPage.addEventListener("click", () => listPage(shownPage - 1));
  if (nextPage) nextPage.addEventListener("click", () => listPage(shownPage + 1));
  if (colourSelect) colourSelect.addEventListener("change", () => setColour(colourSelect.value));
  if (overlayBox) overlayBox.addEventListener("change", () => setOverlay(overlayBox.checked));
  if (flat) flat.addEventListener("change", () => show(currentIndex, true));
  controls.addEventListener("change", render);
  if (window.ResizeObserver) new ResizeObserver(() => { resize(); render(); }).observe(holder);

  window.viewerStats = stats;
  window.reportViewer = {
    count: count,
    current: () => currentIndex,
    show: (i) => show(i),
    showByName: showByName,
    setColour: setColour,
    setOverlay: setOverlay,
    listPage: listPage,
  };
  // The first view's frame is drawn once its files have loaded; preserveDrawingBuffer keeps it readable.
  show(0).then(() => { window.viewerReady = currentIndex >= 0; });
})();
