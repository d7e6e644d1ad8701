// esbuild entry: the parts of three.js the report viewer uses, exposed as one global for a classic
// <script> (ES modules loaded from file:// are blocked by Chromium; an inlined classic script is not).
// Only the names read here are kept (esbuild tree-shakes the namespace's unread members); add names here
// (and rebuild) when report_viewer.js needs more.
import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

globalThis.ShapeFlowThree = {
  AmbientLight: THREE.AmbientLight,
  BufferAttribute: THREE.BufferAttribute,
  BufferGeometry: THREE.BufferGeometry,
  Color: THREE.Color,
  DirectionalLight: THREE.DirectionalLight,
  DoubleSide: THREE.DoubleSide,
  Mesh: THREE.Mesh,
  MeshStandardMaterial: THREE.MeshStandardMaterial,
  OrbitControls,
  PerspectiveCamera: THREE.PerspectiveCamera,
  Points: THREE.Points,
  PointsMaterial: THREE.PointsMaterial,
  Scene: THREE.Scene,
  Vector3: THREE.Vector3,
  WebGLRenderer: THREE.WebGLRenderer,
  REVISION: THREE.REVISION,
};
