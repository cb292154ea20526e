// The 3D view: a job's baked scene (scene.glb: the solved mesh with its light in COLOR_0 and unlit
// materials), drawn by three.js and orbited with the mouse, touch or the keyboard. It opens from
// the camera the image view renders from, with the same exposure and tone curve, so the two start
// alike.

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

// The PNG's `aces` curve is Narkowicz's fit (2015), per channel after exposure, which three.js
// does not have (its ACESFilmic is Hill's fit): it goes in as three.js's custom tone mapping.
THREE.ShaderChunk.tonemapping_pars_fragment = THREE.ShaderChunk.tonemapping_pars_fragment.replace(
  'vec3 CustomToneMapping( vec3 color ) { return color; }',
  `vec3 CustomToneMapping( vec3 color ) {
    vec3 x = max( color * toneMappingExposure, vec3( 0.0 ) );
    return saturate( x * ( 2.51 * x + 0.03 ) / ( x * ( 2.43 * x + 0.59 ) + 0.14 ) );
  }`,
);

/**
 * The PNG's tone curves (the `tonemap` setting) in three.js, each the same function of the
 * exposed linear value: `reinhard` is x / (1 + x) in both, `clamp` is three.js's Linear (min(x, 1)).
 */
const TONE_MAPPINGS = {
  aces: THREE.CustomToneMapping,
  reinhard: THREE.ReinhardToneMapping,
  clamp: THREE.LinearToneMapping,
};

/**
 * How the file asks to be shown. The bake keeps its light in 0..1 (glTF's range for COLOR_0) in a
 * unit per file, and `asset.extras.hemirad` records that unit (`radiance_scale`, W·m⁻²·sr⁻¹ per
 * unit) with the PNG's display transform (`exposure`, `tonemap`) and the camera it is rendered
 * from: the view exposes by radiance_scale × exposure and applies the same tone curve, so it looks
 * as the PNG does. A file without them is shown as it is, from its first camera.
 */
function displayOf(asset) {
  const x = (asset && asset.extras && asset.extras.hemirad) || {};
  const scale = Number(x.radiance_scale) * Number(x.exposure);
  const camera = Number.isInteger(x.camera) ? x.camera : 0;
  if (!(Number.isFinite(scale) && scale > 0)) return { exposure: 1, toneMapping: THREE.NoToneMapping, camera };
  return { exposure: scale, toneMapping: TONE_MAPPINGS[x.tonemap] ?? THREE.LinearToneMapping, camera };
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
    // The file's punctual lights are there for engines that relight it; their light is already in
    // the bake, so the view leaves them off.
    this.root.traverse((o) => {
      if (o.isLight) o.visible = false;
    });
    this.scene.add(this.root);
    const display = displayOf(gltf.asset);
    this.renderer.toneMapping = display.toneMapping;
    this.renderer.toneMappingExposure = display.exposure;
    if (this.job !== job) {
      this.job = job;
      this.frame(gltf, display.camera);
    }
    this.note.hidden = true;
    this.draw();
    this.canvas.dataset.snapshot = String(version);
  }

  /** The view from the file's camera `index`, else one that frames the whole scene. */
  frame(gltf, index) {
    this.root.updateMatrixWorld(true);
    const box = new THREE.Box3().setFromObject(this.root);
    const centre = box.getCenter(new THREE.Vector3());
    const size = box.getSize(new THREE.Vector3()).length() || 1;
    const cam = [gltf.cameras[index], ...gltf.cameras].find((c) => c && c.isPerspectiveCamera);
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
