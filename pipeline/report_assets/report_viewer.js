// The report's interactive asset viewer. A classic script (works from file://), run after
// three_bundle.min.js has defined globalThis.ShapeFlowThree. Reads the meshes embedded by
// pipeline/report.py as JSON (typed arrays in base64) from <script id="report-assets">.
//
// For tests and debugging it exposes:
//   window.viewerReady          true once the first frame of the first asset has been drawn
//   window.viewerStats()        {nonBackground, total, width, height, asset} read back with gl.readPixels
//   window.reportViewer.show(i) switch to asset i (same as the dropdown)
(function () {
  "use strict";
  window.viewerReady = false;
  const BACKGROUND = 0xf3f4f6;  // must match .viewer-canvas background in report.css

  const root = document.getElementById("viewer");
  const dataEl = document.getElementById("report-assets");
  if (!root || !dataEl) return;  // the page has no asset section
  const status = root.querySelector(".viewer-status");
  const select = root.querySelector("select");
  const holder = root.querySelector(".viewer-canvas");
  const info = root.querySelector(".viewer-info");
  const flat = root.querySelector(".viewer-flat");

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

  const data = JSON.parse(dataEl.textContent);
  const assets = data.assets || [];
  if (assets.length === 0) { setStatus("No assets to show."); return; }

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
  // Mostly ambient light: the vertex colours carry the information (canonical coordinates), so shading
  // should show the shape without washing the colours out.
  scene.add(new T.AmbientLight(0xffffff, 1.0));
  const headLight = new T.DirectionalLight(0xffffff, 1.4);
  headLight.position.set(0.3, 0.6, 1.0);
  camera.add(headLight);  // a light that moves with the camera keeps the visible side lit while orbiting
  scene.add(camera);
  const controls = new T.OrbitControls(camera, renderer.domElement);
  controls.enableDamping = false;  // render on demand: no animation loop needed

  let current = null;
  let currentIndex = -1;

  function buildObject(a) {
    const positions = decode(a.positions, Float32Array);
    const n = positions.length / 3;
    const geometry = new T.BufferGeometry();
    geometry.setAttribute("position", new T.BufferAttribute(positions, 3));
    const rgb = decode(a.colors, Uint8Array);
    const colors = new Float32Array(rgb.length);
    for (let i = 0; i < rgb.length; i++) colors[i] = SRGB_TO_LINEAR[rgb[i]];
    geometry.setAttribute("color", new T.BufferAttribute(colors, 3));
    if (a.faces) {
      geometry.setIndex(new T.BufferAttribute(decode(a.faces, Uint32Array), 1));
      geometry.computeVertexNormals();
      const material = new T.MeshStandardMaterial({
        vertexColors: true, side: T.DoubleSide, roughness: 0.8, metalness: 0.0,
        flatShading: Boolean(flat && flat.checked),
      });
      return new T.Mesh(geometry, material);
    }
    geometry.computeBoundingSphere();
    const size = geometry.boundingSphere.radius / Math.max(40, Math.sqrt(n));  // world units
    return new T.Points(geometry, new T.PointsMaterial({ vertexColors: true, size: size }));
  }

  function fitCamera(object) {
    object.geometry.computeBoundingSphere();
    const center = object.geometry.boundingSphere.center.clone();
    const radius = Math.max(object.geometry.boundingSphere.radius, 1e-6);
    const distance = radius / Math.sin((camera.fov * Math.PI) / 360) * 1.15;
    const dir = new T.Vector3(0.9, 0.6, 1.3).normalize();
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

  function show(index) {
    if (index < 0 || index >= assets.length) throw new RangeError("no asset " + index);
    if (current) {
      scene.remove(current);
      current.geometry.dispose();
      current.material.dispose();
    }
    const a = assets[index];
    current = buildObject(a);
    currentIndex = index;
    scene.add(current);
    fitCamera(current);
    resize();
    render();
    if (select && select.selectedIndex !== index) select.selectedIndex = index;
    if (info) {
      const kind = a.faces ? a.n_faces + " faces" : "point cloud";
      info.textContent = a.name + ": " + a.n_vertices + " vertices, " + kind + (a.note ? " (" + a.note + ")" : "");
    }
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
    return { nonBackground: count, total: w * h, width: w, height: h, asset: currentIndex };
  }

  if (select) select.addEventListener("change", () => show(select.selectedIndex));
  if (flat) flat.addEventListener("change", () => {
    if (current && current.isMesh) {
      current.material.flatShading = flat.checked;
      current.material.needsUpdate = true;
      render();
    }
  });
  controls.addEventListener("change", render);
  if (window.ResizeObserver) new ResizeObserver(() => { resize(); render(); }).observe(holder);

  window.viewerStats = stats;
  window.reportViewer = { show: show, count: assets.length };
  show(0);
  setStatus("Drag to rotate, scroll to zoom, right-drag to pan.");
  // show() drew the first frame synchronously, and preserveDrawingBuffer keeps it readable.
  window.viewerReady = true;
})();
