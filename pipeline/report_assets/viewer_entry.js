// esbuild entry: the parts of three.js the report viewer uses, exposed as one global for a classic
// <script> (ES modules loaded from file:// are blocked by Chromium; an inlined classic script is not).
// Named imports keep the bundle tree-shaken; add names here (and rebuild) when report_viewer.js needs more.
import {
  AmbientLight,
  BufferAttribute,
  BufferGeometry,
  Color,
  DirectionalLight,
  DoubleSide,
  Mesh,
  MeshStandardMaterial,
  PerspectiveCamera,
  Points,
  PointsMaterial,
  Scene,
  Vector3,
  WebGLRenderer,
  REVISION,
} from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

globalThis.ShapeFlowThree = {
  AmbientLight,
  BufferAttribute,
  BufferGeometry,
  Color,
  DirectionalLight,
  DoubleSide,
  Mesh,
  MeshStandardMaterial,
  OrbitControls,
  PerspectiveCamera,
  Points,
  PointsMaterial,
  Scene,
  Vector3,
  WebGLRenderer,
  REVISION,
};
