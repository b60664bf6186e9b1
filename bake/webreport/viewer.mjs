// The report's 3D view: OUT/level.glb in three.js, orbit or fly, the baked AO on and off, objects coloured
// by stage or by error, the occluders and the field boxes as overlays, a click shows an object's row.
// Data comes from report/data.js (window.__BAKE: base64 GLBs, field boxes, rows); no server, no fetch.
// The hash `#camera=ex,ey,ez,tx,ty,tz` fixes the camera (glTF's: 60 degree vertical field, near 0.05), as
// the previewer's --camera does, for the browser test's comparison.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const data = window.__BAKE;
const root = document.getElementById('view3d');
const info = document.getElementById('view3d-info');
const status = document.getElementById('view3d-status');

function bytes(b64) {
  const s = atob(b64);
  const out = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
  return out.buffer;
}

// Baked AO as gray: the occlusion texture at TEXCOORD_1 where a primitive has one, else the vertices'
// _AO, else 1. Raw values to the canvas (no tone mapping, no colour-space conversion): what the
// previewer's composite writes for the baked term.
const AO_VS = `
attribute float _ao;
#ifdef USE_LIGHTMAP_AO
attribute vec2 uv1;
#endif
varying vec2 vUv1;
varying float vAo;
void main() {
  #ifdef USE_LIGHTMAP_AO
  vUv1 = uv1;
  #endif
  #ifdef USE_VERTEX_AO
  vAo = _ao;
  #else
  vAo = 1.0;
  #endif
  gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0);
}`;
const AO_FS = `
uniform sampler2D page;
uniform vec3 tint;
varying vec2 vUv1;
varying float vAo;
void main() {
  float ao = vAo;
  #ifdef USE_LIGHTMAP_AO
  ao = texture2D(page, vUv1).r;
  #endif
  gl_FragColor = vec4(tint * ao, 1.0);
}`;
// Without AO: a plain key light, so shapes read.
const PLAIN_FS = `
uniform vec3 tint;
varying vec3 vNormal;
void main() {
  float l = 0.35 + 0.65 * abs(dot(normalize(vNormal), normalize(vec3(0.4, 0.8, 0.45))));
  gl_FragColor = vec4(tint * l, 1.0);
}`;
const PLAIN_VS = `
varying vec3 vNormal;
void main() {
  vNormal = normalize(mat3(modelMatrix) * normal);
  gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0);
}`;

const STAGE_COLOURS = { lightmap_ao: [0.35, 0.65, 1.0], vertex_ao: [1.0, 0.75, 0.3], character_ao: [0.8, 0.4, 1.0],
                        none: [0.7, 0.7, 0.7] };

function errorColour(rms, bound) {
  if (rms === undefined) return [0.7, 0.7, 0.7];
  const t = Math.min(1, rms / bound);
  return [0.2 + 0.8 * t, 0.85 - 0.6 * t, 0.25];
}

function materialFor(mesh, mode) {
  const geo = mesh.geometry;
  const page = mesh.userData.aoMap;
  const row = data.rows[mesh.userData.object] || {};
  let tint = [1, 1, 1];
  if (mode === 'stage') tint = STAGE_COLOURS[row.stage || 'none'];
  if (mode === 'error') tint = errorColour(row.rms, data.max_error);
  if (mode === 'plain') {
    return new THREE.ShaderMaterial({ vertexShader: PLAIN_VS, fragmentShader: PLAIN_FS,
                                      uniforms: { tint: { value: new THREE.Vector3(...tint) } },
                                      side: THREE.DoubleSide });
  }
  const defines = {};
  if (page && geo.attributes.uv1) defines.USE_LIGHTMAP_AO = '';
  else if (geo.attributes._ao) defines.USE_VERTEX_AO = '';
  return new THREE.ShaderMaterial({ vertexShader: AO_VS, fragmentShader: AO_FS, defines,
                                    uniforms: { page: { value: page || null }, tint: { value: new THREE.Vector3(...tint) } },
                                    side: THREE.DoubleSide });
}

function parseCamera() {
  const m = /camera=([^&]+)/.exec(location.hash);
  if (!m) return null;
  const v = m[1].split(',').map(Number);
  return v.length === 6 && v.every(Number.isFinite) ? v : null;
}

async function main() {
  const size = /size=(\d+)x(\d+)/.exec(location.hash);
  const width = size ? Number(size[1]) : Math.min(root.clientWidth || 960, 1280);
  const height = size ? Number(size[2]) : Math.round(width * 9 / 16);
  const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  renderer.setSize(width, height);
  renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
  renderer.setClearColor(0x000000, 1);
  root.prepend(renderer.domElement);
  const scene = new THREE.Scene();
  const camera = new THREE.PerspectiveCamera(60, width / height, 0.05, 1e5);

  const gltf = await new GLTFLoader().parseAsync(bytes(data.level), '');
  scene.add(gltf.scene);
  const meshes = [];
  gltf.scene.traverse((o) => {
    if (!o.isMesh) return;
    let named = o;
    while (named && !data.rows[named.name] && named.parent) named = named.parent;
    o.userData.object = data.rows[named.name] ? named.name : o.name;
    const map = o.material && o.material.aoMap;
    if (map) {
      map.minFilter = THREE.LinearFilter;  // the previewer reads the page bilinearly, no mipmaps
      map.magFilter = THREE.LinearFilter;
      map.generateMipmaps = false;
      map.needsUpdate = true;
    }
    o.userData.aoMap = map || null;
    o.frustumCulled = false;
    meshes.push(o);
  });

  const overlays = new THREE.Group();
  scene.add(overlays);
  const occluders = new THREE.Group();
  if (data.occluders) {
    const occ = await new GLTFLoader().parseAsync(bytes(data.occluders), '');
    occ.scene.traverse((o) => {
      if (o.isMesh) o.material = new THREE.MeshBasicMaterial({ color: 0x3380ff, transparent: true, opacity: 0.3,
                                                               depthTest: false, side: THREE.DoubleSide });
    });
    occluders.add(occ.scene);
  }
  const fields = new THREE.Group();
  for (const f of data.fields) {
    const box = new THREE.Box3(new THREE.Vector3(...f.lo), new THREE.Vector3(...f.hi));
    const helper = new THREE.Box3Helper(box, 0xffcc22);
    helper.matrixAutoUpdate = false;
    helper.matrix.fromArray(f.transform).transpose();  // row-major world transform
    fields.add(helper);
  }
  overlays.add(occluders, fields);
  occluders.visible = fields.visible = false;

  const bounds = new THREE.Box3().setFromObject(gltf.scene);
  const centre = bounds.getCenter(new THREE.Vector3());
  const extent = bounds.getSize(new THREE.Vector3()).length();
  const given = parseCamera();
  const controls = new OrbitControls(camera, renderer.domElement);
  if (given) {
    camera.position.set(given[0], given[1], given[2]);
    controls.target.set(given[3], given[4], given[5]);
  } else {
    camera.position.copy(centre).add(new THREE.Vector3(0.35, 0.3, 0.5).multiplyScalar(extent * 0.6));
    controls.target.copy(centre);
  }
  controls.update();

  let mode = /mode=(\w+)/.exec(location.hash)?.[1] || 'ao';
  function apply() {
    for (const m of meshes) m.material = materialFor(m, mode);
    render();
  }
  function render() { renderer.render(scene, camera); }
  controls.addEventListener('change', render);

  // Fly: WASD along the view, QE down and up, at a speed set by the level's size.
  const held = new Set();
  let fly = false;
  window.addEventListener('keydown', (e) => { if (fly) held.add(e.key.toLowerCase()); });
  window.addEventListener('keyup', (e) => held.delete(e.key.toLowerCase()));
  let last = performance.now();
  function tick(now) {
    const dt = Math.min(0.1, (now - last) / 1000);
    last = now;
    if (fly && held.size) {
      const fwd = new THREE.Vector3();
      camera.getWorldDirection(fwd);
      const right = new THREE.Vector3().crossVectors(fwd, camera.up).normalize();
      const move = new THREE.Vector3();
      if (held.has('w')) move.add(fwd);
      if (held.has('s')) move.sub(fwd);
      if (held.has('d')) move.add(right);
      if (held.has('a')) move.sub(right);
      if (held.has('e')) move.y += 1;
      if (held.has('q')) move.y -= 1;
      move.multiplyScalar(dt * extent / 20);
      camera.position.add(move);
      controls.target.add(move);
      controls.update();
    }
    requestAnimationFrame(tick);
  }
  requestAnimationFrame(tick);

  const buttons = {
    'view3d-ao': () => { mode = mode === 'ao' ? 'plain' : 'ao'; apply(); },
    'view3d-stage': () => { mode = 'stage'; apply(); },
    'view3d-error': () => { mode = 'error'; apply(); },
    'view3d-occluders': () => { occluders.visible = !occluders.visible; render(); },
    'view3d-fields': () => { fields.visible = !fields.visible; render(); },
    'view3d-fly': (b) => { fly = !fly; b.textContent = fly ? 'fly (WASD QE): on' : 'fly: off'; },
  };
  for (const [id, fn] of Object.entries(buttons)) {
    const b = document.getElementById(id);
    if (b) b.addEventListener('click', () => fn(b));
  }

  const ray = new THREE.Raycaster();
  renderer.domElement.addEventListener('click', (e) => {
    const r = renderer.domElement.getBoundingClientRect();
    ray.setFromCamera(new THREE.Vector2(((e.clientX - r.left) / r.width) * 2 - 1,
                                        -((e.clientY - r.top) / r.height) * 2 + 1), camera);
    const hit = ray.intersectObjects(meshes, false)[0];
    if (!hit) return;
    const name = hit.object.userData.object;
    info.textContent = name + '\n' + JSON.stringify(data.rows[name] || {}, null, 1);
    const row = document.getElementById('row-' + name);
    if (row) row.scrollIntoView({ block: 'nearest' });
  });

  apply();
  status.textContent = `${meshes.length} meshes; ${renderer.capabilities.isWebGL2 ? 'WebGL 2' : 'WebGL'}`;
  window.__bakeReady = true;
}

main().catch((e) => {
  status.textContent = 'error: ' + e;
  console.error(e);
  window.__bakeReady = true;
});
