// The 3D view: a job's baked scene (scene.glb: the solved mesh with its light in COLOR_0 and unlit
// materials), drawn by three.js and orbited with the mouse, touch or the keyboard. It opens from
// the scene's first camera, the one the image view renders from, so the two start alike.

import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

/** Orbit step of one arrow key press, radians, and zoom factor of one + or − press. */
const KEY_ANGLE = Math.PI / 36;
const KEY_ZOOM = 1.15;

function disposeTree(root) {
  root.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
    const materials = Array.isArray(o.material) ? o.material : o.material ? [o.material] : [];
    for (const m of materials) {
      for (const value of Object.values(m)) if (value && value.isTexture) value.dispose();
      m.dispose();
    }
  });
}

/**
 * How the file asks to be shown. The bake keeps its light in 0..1 (glTF's range for COLOR_0) and
 * records in the asset's extras how the PNG displayed it; where it says so, the view applies the
 * same exposure and ACES tone curve, else it shows COLOR_0 as it is.
 */
function displayOf(asset) {
  const x = (asset && asset.extras && (asset.extras.hemirad || asset.extras)) || {};
  const scale = Number(x.display_scale);
  if (Number.isFinite(scale) && scale > 0) return { exposure: scale, toneMapping: THREE.ACESFilmicToneMapping };
  return { exposure: 1, toneMapping: THREE.NoToneMapping };
}

export class SceneView {
  /** A view on `canvas`, or one that only says why it cannot draw (no WebGL 2). */
  static create(canvas, note) {
    const probe = document.createElement('canvas');
    if (!probe.getContext('webgl2')) {
      note.textContent = 'This browser cannot draw the 3D view (it has no WebGL 2).';
      return null;
    }
    return new SceneView(canvas, note);
  }

  constructor(canvas, note) {
    this.canvas = canvas;
    this.note = note;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x000000);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.01, 1000);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.addEventListener('change', () => this.draw());
    this.loader = new GLTFLoader();
    this.root = null;
    this.job = null;
    canvas.addEventListener('keydown', (e) => this.key(e));
    new ResizeObserver(() => this.resize()).observe(canvas);
  }

  resize() {
    const w = this.canvas.clientWidth;
    const h = this.canvas.clientHeight;
    if (w === 0 || h === 0) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.draw();
  }

  draw() {
    this.renderer.render(this.scene, this.camera);
  }

  message(text) {
    this.note.textContent = text;
    this.note.hidden = false;
  }

  clear(text) {
    if (this.root) {
      this.scene.remove(this.root);
      disposeTree(this.root);
      this.root = null;
    }
    this.job = null;
    delete this.canvas.dataset.snapshot;
    this.message(text);
    this.draw();
  }

  /** Loads the baked scene at `url` (job `job`, snapshot `version`); a job's first sets the view. */
  async show(url, job, version) {
    const res = await fetch(url, { cache: 'no-cache' });
    if (!res.ok) {
      const type = res.headers.get('content-type') || '';
      const p = type.startsWith('application/problem+json') ? await res.json() : { title: res.statusText, detail: `the server answered ${res.status}` };
      const e = new Error(p.detail);
      Object.assign(e, p);
      throw e;
    }
    const bytes = await res.arrayBuffer();
    const gltf = await this.loader.parseAsync(bytes, '');
    if (this.root) {
      this.scene.remove(this.root);
      disposeTree(this.root);
    }
    this.root = gltf.scene;
    this.scene.add(this.root);
    const display = displayOf(gltf.asset);
    this.renderer.toneMapping = display.toneMapping;
    this.renderer.toneMappingExposure = display.exposure;
    if (this.job !== job) {
      this.job = job;
      this.frame(gltf);
    }
    this.note.hidden = true;
    this.draw();
    this.canvas.dataset.snapshot = String(version);
  }

  /** The view from the scene's first camera, else one that frames the whole scene. */
  frame(gltf) {
    this.root.updateMatrixWorld(true);
    const box = new THREE.Box3().setFromObject(this.root);
    const centre = box.getCenter(new THREE.Vector3());
    const size = box.getSize(new THREE.Vector3()).length() || 1;
    const cam = gltf.cameras.find((c) => c.isPerspectiveCamera);
    if (cam) {
      const position = cam.getWorldPosition(new THREE.Vector3());
      const forward = cam.getWorldDirection(new THREE.Vector3());
      this.camera.position.copy(position);
      this.camera.quaternion.copy(cam.getWorldQuaternion(new THREE.Quaternion()));
      this.camera.fov = cam.fov;
      // Orbit about the point of the view axis nearest the scene's centre.
      const along = Math.max(centre.clone().sub(position).dot(forward), size * 0.05);
      this.controls.target.copy(position).addScaledVector(forward, along);
    } else {
      this.camera.position.copy(centre).add(new THREE.Vector3(0, 0, size * 1.2));
      this.controls.target.copy(centre);
    }
    this.camera.near = size * 1e-3;
    this.camera.far = size * 100;
    this.camera.updateProjectionMatrix();
    this.controls.update();
  }

  /** Arrow keys orbit, + and − zoom (OrbitControls' own keys pan). */
  key(e) {
    const offset = this.camera.position.clone().sub(this.controls.target);
    const s = new THREE.Spherical().setFromVector3(offset);
    switch (e.key) {
      case 'ArrowLeft': s.theta -= KEY_ANGLE; break;
      case 'ArrowRight': s.theta += KEY_ANGLE; break;
      case 'ArrowUp': s.phi -= KEY_ANGLE; break;
      case 'ArrowDown': s.phi += KEY_ANGLE; break;
      case '+': case '=': s.radius /= KEY_ZOOM; break;
      case '-': case '_': s.radius *= KEY_ZOOM; break;
      default: return;
    }
    e.preventDefault();
    s.makeSafe();
    this.camera.position.copy(this.controls.target).add(offset.setFromSpherical(s));
    this.camera.lookAt(this.controls.target);
    this.controls.update();
  }
}
