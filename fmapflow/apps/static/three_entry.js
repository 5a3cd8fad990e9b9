// The parts of three.js that `fmapflow view` uses, bundled as one classic script (global THREE).
export {
  AmbientLight, BufferAttribute, BufferGeometry, Color, ColorManagement, DirectionalLight,
  DoubleSide, LinearSRGBColorSpace, Mesh, MeshBasicMaterial, MeshLambertMaterial,
  PerspectiveCamera, REVISION, Raycaster, Scene, SphereGeometry, Vector2, Vector3,
  WebGLRenderer,
} from "three";
export { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
