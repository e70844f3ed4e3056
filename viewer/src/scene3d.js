// The 3D view: scattered points, one wireframe box per detection with its label, the
// reconstructed meshes, the keyframes' camera frusta; orbit / pan / zoom and a top view.
// World frame as in FORMAT.md: z up, metres.

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { LineMaterial } from "three/addons/lines/LineMaterial.js";
import { LineSegments2 } from "three/addons/lines/LineSegments2.js";
import { LineSegmentsGeometry } from "three/addons/lines/LineSegmentsGeometry.js";
import { CSS2DObject, CSS2DRenderer } from "three/addons/renderers/CSS2DRenderer.js";
import { frustumCorners } from "./project.js";

const BOX_WIDTH = 2.5; // pixels
const SELECTED_WIDTH = 6;
const FRUSTUM_DEPTH = 0.25; // metres
const POINT_SIZE = 2.5; // pixels
const PLAIN_POINT = new THREE.Color(0x8a8f99);
const CLICK_SLOP = 4; // pixels the pointer may move between down and up for a click

function srgb(rgb) {
  return new THREE.Color().setRGB(rgb[0] / 255, rgb[1] / 255, rgb[2] / 255, THREE.SRGBColorSpace);
}

function cssColor(rgb) {
  return `rgb(${rgb[0]}, ${rgb[1]}, ${rgb[2]})`;
}

export class SceneView {
  /** container: the element to fill; constants: the page data (class colours, box edges, LUT). */
  constructor(container, constants) {
    this.container = container;
    this.constants = constants;
    this.classColors = constants.class_colors.map(srgb);
    this.scoreColors = constants.score_colors.map(srgb);
    this.boxes = []; // per detection: {det, lines, fill, label}
    this.meshes = [];
    this.onPick = () => {};

    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    this.renderer.setClearColor(0xfbfbfc);
    container.appendChild(this.renderer.domElement);
    this.labels = new CSS2DRenderer();
    Object.assign(this.labels.domElement.style, { position: "absolute", top: "0", left: "0",
                                                  pointerEvents: "none" });
    container.appendChild(this.labels.domElement);

    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(50, 1, 0.02, 200);
    this.camera.up.set(0, 0, 1);
    this.scene.add(new THREE.AmbientLight(0xffffff, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.8);
    sun.position.set(2, -3, 5);
    this.scene.add(sun);
    this.groups = {};
    for (const name of ["points", "boxes", "meshes", "cameras"]) {
      this.groups[name] = new THREE.Group();
      this.scene.add(this.groups[name]);
    }
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.addEventListener("change", () => this.render());
    this.listenForClicks();
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  listenForClicks() {
    const el = this.renderer.domElement;
    let down = null;
    el.addEventListener("pointerdown", (e) => { down = [e.clientX, e.clientY]; });
    el.addEventListener("pointerup", (e) => {
      if (!down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > CLICK_SLOP) return;
      const rect = el.getBoundingClientRect();
      const ndc = new THREE.Vector2(((e.clientX - rect.left) / rect.width) * 2 - 1,
                                    -((e.clientY - rect.top) / rect.height) * 2 + 1);
      const ray = new THREE.Raycaster();
      ray.setFromCamera(ndc, this.camera);
      const shown = this.boxes.filter((b) => b.group.visible).map((b) => b.fill);
      const hit = ray.intersectObjects(shown, false)[0];
      this.onPick(hit ? hit.object.userData.detection : null);
    });
  }

  resize() {
    const w = Math.max(1, this.container.clientWidth);
    const h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h);
    this.labels.setSize(w, h);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    for (const b of this.boxes) b.lines.material.resolution.set(w, h);
    this.render();
  }

  clear() {
    for (const group of Object.values(this.groups)) {
      for (const child of [...group.children]) {
        group.remove(child);
        child.traverse((o) => {
          if (o.geometry) o.geometry.dispose();
          if (o.material) o.material.dispose();
          if (o.element) o.element.remove();
        });
      }
    }
    this.boxes = [];
    this.meshes = [];
  }

  /** Draws a new result (normalised by payload.js) and frames the camera on it. */
  setResult(result) {
    this.clear();
    this.result = result;
    this.addPoints(result);
    for (const det of result.detections) this.addBox(det);
    for (const m of result.meshes) this.addMesh(m, result.detections[m.detection]);
    for (const f of result.frames) this.addFrustum(f);
    this.home = this.fit();
    this.resetView();
  }

  addPoints(result) {
    const n = result.scores.length;
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.BufferAttribute(result.points, 3));
    const colors = new Float32Array(3 * n);
    const lut = this.scoreColors;
    for (let i = 0; i < n; i++) {
      const level = Math.max(0, Math.min(lut.length - 1, Math.round(result.scores[i] * (lut.length - 1))));
      lut[level].toArray(colors, 3 * i);
    }
    this.scoreColorArray = colors;
    geometry.setAttribute("color", new THREE.BufferAttribute(colors.slice(), 3));
    const material = new THREE.PointsMaterial({ size: POINT_SIZE, sizeAttenuation: false,
                                                vertexColors: true });
    this.points = new THREE.Points(geometry, material);
    this.groups.points.add(this.points);
  }

  addBox(det) {
    const edges = this.constants.box_edges;
    const positions = [];
    for (const [i, j] of edges) positions.push(...det.corners[i], ...det.corners[j]);
    const geometry = new LineSegmentsGeometry().setPositions(positions);
    const material = new LineMaterial({ color: this.classColors[det.classId], linewidth: BOX_WIDTH,
                                        transparent: true });
    material.resolution.set(this.container.clientWidth || 1, this.container.clientHeight || 1);
    const lines = new LineSegments2(geometry, material);
    lines.computeLineDistances();

    // An invisible-looking solid of the box, for picking by click (and a faint fill).
    const solid = new THREE.BoxGeometry(...det.size);
    const fill = new THREE.Mesh(solid, new THREE.MeshBasicMaterial({
      color: this.classColors[det.classId], transparent: true, opacity: 0.06, depthWrite: false,
    }));
    fill.position.set(...det.center);
    fill.rotation.z = det.yaw;
    fill.userData.detection = det.index;

    const tag = document.createElement("div");
    tag.className = "box-label";
    tag.textContent = `${det.label} ${det.score.toFixed(2)}`;
    tag.style.background = cssColor(this.constants.class_colors[det.classId]);
    const label = new CSS2DObject(tag);
    const top = det.corners.reduce((m, c) => Math.max(m, c[2]), -Infinity);
    label.position.set(det.center[0], det.center[1], top);
    label.center.set(0.5, 1.2);

    const group = new THREE.Group();
    group.add(lines, fill, label);
    this.groups.boxes.add(group);
    this.boxes.push({ det, group, lines, fill, label, tag });
  }

  addMesh(m, det) {
    if (!det) return;
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.BufferAttribute(m.vertices, 3));
    geometry.setIndex(new THREE.BufferAttribute(m.faces, 1));
    geometry.computeVertexNormals();
    const material = new THREE.MeshStandardMaterial({
      color: this.classColors[det.classId], roughness: 0.85, metalness: 0, side: THREE.DoubleSide,
      transparent: true, opacity: 0.6,
    });
    const mesh = new THREE.Mesh(geometry, material);
    mesh.userData.detection = det.index;
    this.groups.meshes.add(mesh);
    this.meshes.push({ det, mesh });
  }

  addFrustum(f) {
    const corners = frustumCorners(f.K, f.pose, f.width, f.height, FRUSTUM_DEPTH);
    const eye = [f.pose[0][3], f.pose[1][3], f.pose[2][3]];
    const positions = [];
    for (let k = 0; k < 4; k++) {
      positions.push(...eye, ...corners[k], ...corners[k], ...corners[(k + 1) % 4]);
    }
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute("position", new THREE.Float32BufferAttribute(positions, 3));
    const lines = new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ color: 0x4a5060 }));
    this.groups.cameras.add(lines);
  }

  /** Bounding sphere of the points and cameras (of everything when there are none). */
  fit() {
    const box = new THREE.Box3();
    for (const name of ["points", "cameras"]) box.expandByObject(this.groups[name]);
    if (box.isEmpty()) for (const group of Object.values(this.groups)) box.expandByObject(group);
    if (box.isEmpty()) return { center: new THREE.Vector3(), radius: 2 };
    const sphere = box.getBoundingSphere(new THREE.Sphere());
    return { center: sphere.center, radius: Math.max(sphere.radius, 0.5) };
  }

  distance() {
    const fov = THREE.MathUtils.degToRad(this.camera.fov);
    return 0.75 * this.home.radius / Math.sin(Math.min(fov, fov * this.camera.aspect) / 2);
  }

  resetView() {
    const { center } = this.home;
    const d = this.distance();
    this.camera.position.set(center.x + 0.55 * d, center.y - 0.65 * d, center.z + 0.52 * d);
    this.controls.target.copy(center);
    this.controls.update();
    this.render();
  }

  topView() {
    const { center } = this.home;
    // a hair off the pole, so that the orbit keeps its heading (world +y up on screen)
    this.camera.position.set(center.x, center.y - 1e-3, center.z + this.distance());
    this.controls.target.copy(center);
    this.controls.update();
    this.render();
  }

  /** Where a detection's centre is drawn: [x, y] CSS pixels from the canvas's top left. */
  screenPosition(index) {
    const b = this.boxes.find((x) => x.det.index === index);
    if (!b) return null;
    const p = new THREE.Vector3(...b.det.center).project(this.camera);
    const rect = this.renderer.domElement.getBoundingClientRect();
    return [((p.x + 1) / 2) * rect.width, ((1 - p.y) / 2) * rect.height];
  }

  /** Applies the filter, the selection and the toggles of the view state. */
  update(state) {
    let drawn = 0;
    for (const b of this.boxes) {
      const shown = state.shows(b.det);
      b.group.visible = shown;
      b.label.visible = shown;
      drawn += shown ? 1 : 0;
      const selected = state.selected === b.det.index;
      const dim = state.selected !== null && !selected;
      b.lines.material.linewidth = selected ? SELECTED_WIDTH : BOX_WIDTH;
      b.lines.material.opacity = dim ? 0.3 : 1;
      b.fill.material.opacity = selected ? 0.22 : 0.06;
      b.tag.classList.toggle("dim", dim);
    }
    for (const m of this.meshes) {
      m.mesh.visible = state.showMeshes && state.shows(m.det);
      const selected = state.selected === m.det.index;
      m.mesh.material.opacity = state.selected === null ? 0.6 : selected ? 0.95 : 0.12;
    }
    this.groups.cameras.visible = state.showCameras;
    if (this.points) {
      const colors = this.points.geometry.attributes.color;
      if (state.plainPoints) {
        for (let i = 0; i < colors.count; i++) PLAIN_POINT.toArray(colors.array, 3 * i);
      } else {
        colors.array.set(this.scoreColorArray);
      }
      colors.needsUpdate = true;
    }
    this.container.dataset.drawnBoxes = String(drawn);
    this.container.dataset.drawnMeshes = String(this.meshes.filter((m) => m.mesh.visible).length);
    this.render();
  }

  render() {
    this.renderer.render(this.scene, this.camera);
    this.labels.render(this.scene, this.camera);
  }
}

/** A SceneView, or null with the reason shown in the container when WebGL is unavailable. */
export function createSceneView(container, constants) {
  try {
    return new SceneView(container, constants);
  } catch (err) {
    const note = document.createElement("div");
    note.className = "note";
    note.textContent = `The 3D view needs WebGL, which this browser does not give: ${err.message}`;
    container.appendChild(note);
    return null;
  }
}
