// The 3D view of one part: a glTF (the part's triangles, and the cloud it was
// reconstructed from as points) drawn with three.js, turned and zoomed with the mouse.
// Drawn on demand (on load and when the camera moves), so an idle page costs nothing.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";

const BACKGROUND = 0xf4f5f7;
const PART_COLOUR = 0x9db4d0;
const EDGE_COLOUR = 0x1d2733;
const CLOUD_COLOUR = 0xe67e22;
const EDGE_ANGLE_DEG = 30;  // a crease sharper than this is drawn as an edge

export class PartView {
  constructor(container, width = 520, height = 380) {
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(1);
    this.renderer.setSize(width, height);
    this.canvas = this.renderer.domElement;
    this.canvas.className = "view3d";
    container.prepend(this.canvas);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(BACKGROUND);
    this.camera = new THREE.PerspectiveCamera(35, width / height, 0.01, 1e7);
    this.camera.up.set(0, 0, 1);  // parts are modelled z-up
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x667788, 2.2));
    const key = new THREE.DirectionalLight(0xffffff, 1.6);
    key.position.set(1, -1.5, 2);
    this.camera.add(key);
    this.scene.add(this.camera);
    this.controls = new OrbitControls(this.camera, this.canvas);
    this.controls.addEventListener("change", () => this.draw());
    this.loader = new GLTFLoader();
    this.content = null;
    this.cloud = null;
    this.showCloud = true;
  }

  // Show the glTF at `url` (replacing what was shown); resolves once it is drawn.
  async load(url) {
    const gltf = await this.loader.loadAsync(url);
    if (this.content) this.scene.remove(this.content);
    this.content = gltf.scene;
    this.cloud = null;
    const meshes = [];
    this.content.traverse((node) => {
      if (node.isMesh) meshes.push(node);
      if (node.isPoints) {
        node.material = new THREE.PointsMaterial({ color: CLOUD_COLOUR, size: 2.5, sizeAttenuation: false });
        node.visible = this.showCloud;
        this.cloud = node;
      }
    });
    for (const mesh of meshes) {
      mesh.material = new THREE.MeshStandardMaterial({
        color: PART_COLOUR, metalness: 0.05, roughness: 0.65, side: THREE.DoubleSide,
        polygonOffset: true, polygonOffsetFactor: 1, polygonOffsetUnits: 1,
      });
      const edges = new THREE.EdgesGeometry(mesh.geometry, EDGE_ANGLE_DEG);
      mesh.add(new THREE.LineSegments(edges, new THREE.LineBasicMaterial({ color: EDGE_COLOUR })));
    }
    this.scene.add(this.content);
    this.frame(meshes.length ? meshes : [this.content]);
    this.canvas.dataset.loaded = url;
    this.draw();
  }

  // Point the camera at the part from above and to the side, the whole part in view.
  frame(objects) {
    const box = new THREE.Box3();
    for (const o of objects) box.expandByObject(o);
    const centre = box.getCenter(new THREE.Vector3());
    const radius = Math.max(box.getSize(new THREE.Vector3()).length() / 2, 1e-6);
    const distance = radius / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2)) * 1.1;
    const direction = new THREE.Vector3(1.0, -1.3, 0.9).normalize();
    this.camera.position.copy(centre).addScaledVector(direction, distance);
    this.camera.near = distance / 100;
    this.camera.far = distance * 100;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(centre);
    this.controls.update();
  }

  setCloudVisible(visible) {
    this.showCloud = visible;
    if (this.cloud) this.cloud.visible = visible;
    this.draw();
  }

  draw() {
    this.renderer.render(this.scene, this.camera);
  }

  // Give the WebGL context back (a browser keeps only a few alive at once).
  dispose() {
    this.controls.dispose();
    this.renderer.dispose();
    this.renderer.forceContextLoss();
    this.canvas.remove();
  }
}
