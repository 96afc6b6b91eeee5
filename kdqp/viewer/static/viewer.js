// kdqp plan viewer: draws the page data of kdqp/viewer/scene.py with three.js.
//
// Data (JSON in #kdqp-data): t (K) [s]; shapes (M) with their sizes [m]; poses (K×M×7,
// [x, y, z, qx, qy, qz, qw], world frame); tools (K×R×7); skeletons (K×R×(n+2)×3);
// object (K×7 or null); paths (list of point lists); closest {clearance (K) [m], pair,
// a, b (K×3)}; plan_clearance (K or null); robots [{name, joints, q, qd, qdd?}];
// sample_index (K): each drawn sample's index in the result, of sample_total; visuals (V)
// and visual_poses (K×V×7): URDF visual shapes, when the page was given their files.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const data = JSON.parse(document.getElementById('kdqp-data').textContent);
const K = data.t.length;
const ROBOT_COLOURS = [0x4e79a7, 0x59a14f, 0xb07aa1, 0x76b7b2, 0xedc948, 0xe15759];
const OBJECT_COLOUR = 0xf28e2b;
const OBSTACLE_COLOUR = 0x9a9a9a;
const SPEEDS = [0.1, 0.25, 0.5, 1, 2, 4];

THREE.Object3D.DEFAULT_UP.set(0, 0, 1);

const view = document.getElementById('view');
const renderer = new THREE.WebGLRenderer({ antialias: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
renderer.setClearColor(0xf4f5f7);
view.appendChild(renderer.domElement);
const scene = new THREE.Scene();
const camera = new THREE.PerspectiveCamera(40, 1, 0.01, 100);
const controls = new OrbitControls(camera, renderer.domElement);
scene.add(new THREE.HemisphereLight(0xffffff, 0x8a8f99, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.6);
sun.position.set(2, -3, 5);
scene.add(sun);

// ---- helpers ------------------------------------------------------------------------
function setPose(obj, p) {
  obj.position.set(p[0], p[1], p[2]);
  obj.quaternion.set(p[3], p[4], p[5], p[6]);
}

function material(colour, opacity = 1) {
  return new THREE.MeshStandardMaterial({
    color: colour, roughness: 0.6, metalness: 0.05, transparent: opacity < 1, opacity,
  });
}

function shapeGeometry(s) {
  let g;
  if (s.kind === 'sphere') g = new THREE.SphereGeometry(s.radius, 24, 16);
  else if (s.kind === 'capsule') g = new THREE.CapsuleGeometry(s.radius, s.length, 8, 20);
  else if (s.kind === 'cylinder') g = new THREE.CylinderGeometry(s.radius, s.radius, s.length, 28);
  else if (s.kind === 'box') g = new THREE.BoxGeometry(s.size[0], s.size[1], s.size[2]);
  else {
    g = new THREE.BufferGeometry();
    const pos = [];
    for (const tri of s.triangles) for (const i of tri) pos.push(...s.vertices[i]);
    g.setAttribute('position', new THREE.Float32BufferAttribute(pos, 3));
    g.computeVertexNormals();
    return g;
  }
  if (s.kind === 'capsule' || s.kind === 'cylinder') g.rotateX(Math.PI / 2); // y → z axis
  return g;
}

// A unit cylinder along y, placed between two points by rod(mesh, a, b).
const ROD = new THREE.CylinderGeometry(1, 1, 1, 12);
const Y = new THREE.Vector3(0, 1, 0);
function rod(mesh, a, b, radius) {
  const pa = new THREE.Vector3(...a);
  const d = new THREE.Vector3(...b).sub(pa);
  const len = d.length();
  mesh.visible = len > 1e-9;
  if (!mesh.visible) return;
  mesh.position.copy(pa).addScaledVector(d, 0.5);
  mesh.quaternion.setFromUnitVectors(Y, d.divideScalar(len));
  mesh.scale.set(radius, len, radius);
}

function robotColour(name) {
  const i = data.robots.findIndex((r) => r.name === name);
  return i < 0 ? OBSTACLE_COLOUR : ROBOT_COLOURS[i % ROBOT_COLOURS.length];
}

// ---- scene size (every drawn point over every sample) ---------------------------------
const box = new THREE.Box3();
for (const frame of data.skeletons) for (const sk of frame) for (const p of sk) box.expandByPoint(new THREE.Vector3(...p));
for (const path of data.paths) for (const p of path) box.expandByPoint(new THREE.Vector3(...p));
function shapeRadius(s) {
  // Radius of a ball about the shape's origin holding the whole shape [m].
  if (s.kind === 'sphere') return s.radius;
  if (s.kind === 'capsule' || s.kind === 'cylinder') return s.radius + s.length / 2;
  if (s.kind === 'box') return Math.hypot(...s.size) / 2;
  return Math.max(...s.vertices.map((v) => Math.hypot(...v)));
}
function expandByShapes(shapes, poses) {
  shapes.forEach((s, i) => {
    const r = shapeRadius(s), p = poses[i];
    box.expandByPoint(new THREE.Vector3(p[0] - r, p[1] - r, p[2] - r));
    box.expandByPoint(new THREE.Vector3(p[0] + r, p[1] + r, p[2] + r));
  });
}
if (data.poses.length) expandByShapes(data.shapes, data.poses[0]);
if ((data.visuals || []).length) expandByShapes(data.visuals, data.visual_poses[0]);
const size = Math.max(box.getSize(new THREE.Vector3()).length(), 0.2);
const centre = box.getCenter(new THREE.Vector3());

// ---- static dressing ------------------------------------------------------------------
const grid = new THREE.GridHelper(Math.ceil(size * 2), Math.ceil(size * 2) * 10, 0xb9bec7, 0xdde0e5);
grid.rotateX(Math.PI / 2);
scene.add(grid);
scene.add(new THREE.AxesHelper(0.1 * size));
for (const path of data.paths) {
  const g = new THREE.BufferGeometry().setFromPoints(path.map((p) => new THREE.Vector3(...p)));
  scene.add(new THREE.Line(g, new THREE.LineBasicMaterial({ color: 0x333a44 })));
}

// ---- moving things (all under `moving`, for the screen-region query of the tests) ------
const moving = new THREE.Group();
scene.add(moving);
const shapeMeshes = data.shapes.map((s, i) => {
  const colour = s.object ? OBJECT_COLOUR : (robotColour(s.group));
  const mesh = new THREE.Mesh(shapeGeometry(s), material(colour, s.static && !s.object && robotColour(s.group) === OBSTACLE_COLOUR ? 0.85 : 1));
  if (s.static) setPose(mesh, data.poses[0][i]);
  (s.static ? scene : moving).add(mesh);
  return mesh;
});
// Visual shapes (URDF <visual>, when its mesh files could be read) move with their robot;
// the collision shapes of those robots are then shown on demand only.
const visuals = data.visuals || [];
const visualMeshes = visuals.map((s) => {
  const mesh = new THREE.Mesh(shapeGeometry(s), material(robotColour(s.group)));
  moving.add(mesh);
  return mesh;
});
const withVisuals = new Set(visuals.map((s) => s.group));
function showCollisionShapes(on) {
  data.shapes.forEach((s, i) => { if (!s.object && withVisuals.has(s.group)) shapeMeshes[i].visible = on; });
  dirty = true;
}
const hasShapes = data.shapes.some((s) => !s.static && !s.object) || visuals.length > 0;
const jointRadius = hasShapes ? 0.004 * size : 0.012 * size;
const skeletons = data.robots.map((r, i) => {
  const m = material(ROBOT_COLOURS[i % ROBOT_COLOURS.length]);
  const dark = material(0x2b2f36);
  const n = data.skeletons[0][i].length;
  const rods = [], balls = [];
  for (let j = 0; j < n; j++) {
    if (j + 1 < n) { const c = new THREE.Mesh(ROD, m); moving.add(c); rods.push(c); }
    const b = new THREE.Mesh(new THREE.SphereGeometry(1, 16, 10), dark);
    b.scale.setScalar(jointRadius * 1.5);
    moving.add(b);
    balls.push(b);
  }
  return { rods, balls };
});
const toolAxes = data.robots.map(() => { const a = new THREE.AxesHelper(0.08 * size); moving.add(a); return a; });
const objectAxes = data.object ? new THREE.AxesHelper(0.14 * size) : null;
if (objectAxes) moving.add(objectAxes);
// The closest pair's segment is drawn over everything (it often runs inside a link).
const closestRod = new THREE.Mesh(ROD, new THREE.MeshBasicMaterial({ color: 0x2ca02c, depthTest: false }));
const witnessA = new THREE.Mesh(new THREE.SphereGeometry(1, 14, 10), closestRod.material);
const witnessB = new THREE.Mesh(witnessA.geometry, closestRod.material);
for (const m of [closestRod, witnessA, witnessB]) { m.renderOrder = 10; moving.add(m); }

// ---- side panel -----------------------------------------------------------------------
const el = (id) => document.getElementById(id);
el('status').textContent = data.status + (data.message ? ` — ${data.message}` : '');
el('status').className = data.status === 'ok' ? 'ok' : 'bad';
el('safety').textContent = `safety ${(1e3 * data.safety_distance).toFixed(1)} mm · influence ${(1e3 * data.influence_distance).toFixed(0)} mm · ${data.pair_count} pairs`;
el('segment-legend').hidden = data.pair_count === 0;
const fmt = (x, d = 3) => (x === null || x === undefined ? '—' : x.toFixed(d));

function bar(value, lo, hi) {
  // Share of [lo, hi] (null: unbounded) as a CSS width; outside → the "over" class.
  if (lo === null || hi === null || !(hi > lo)) return { left: 50, over: false, known: false };
  const s = (value - lo) / (hi - lo);
  return { left: Math.min(100, Math.max(0, 100 * s)), over: s < -1e-9 || s > 1 + 1e-9, known: true };
}

const jointRows = data.robots.map((r, i) => {
  const section = document.createElement('section');
  const heading = document.createElement('h3'); // names are user input: text, never HTML
  heading.style.color = `#${ROBOT_COLOURS[i % ROBOT_COLOURS.length].toString(16).padStart(6, '0')}`;
  heading.textContent = r.name;
  section.appendChild(heading);
  const table = document.createElement('table');
  table.className = 'joints';
  const hasQdd = Array.isArray(r.qdd);
  table.innerHTML = `<tr><th>joint</th><th>q</th><th>in limits</th><th>q̇</th><th>in ± limit</th>${hasQdd ? '<th>q̈</th><th>in ± limit</th>' : ''}</tr>`;
  const rows = r.joints.map((j) => {
    const tr = document.createElement('tr');
    tr.innerHTML = `<td class="joint-name"></td><td class="num q"></td><td><div class="bar"><i></i></div></td>` +
      `<td class="num qd"></td><td><div class="bar speed"><i></i></div></td>` +
      (hasQdd ? '<td class="num qdd"></td><td><div class="bar accel"><i></i></div></td>' : '');
    tr.querySelector('.joint-name').textContent = j.name;
    table.appendChild(tr);
    return tr;
  });
  section.appendChild(table);
  el('robots').appendChild(section);
  return rows;
});

function updatePanel(k) {
  const c = data.closest.clearance[k];
  const pair = data.closest.pair[k];
  const readout = el('clearance');
  readout.textContent = c === null ? (data.pair_count ? 'no pair' : 'no collision shapes checked') : `${(1e3 * c).toFixed(3)} mm`;
  readout.dataset.m = c === null ? '' : String(c);
  readout.className = clearanceClass(c);
  el('pair').textContent = pair ? `${pair[0]} – ${pair[1]}` : '';
  const plan = data.plan_clearance ? data.plan_clearance[k] : null;
  el('plan-clearance').textContent = plan === null || plan === undefined ? '' : `plan's figure: ${(1e3 * plan).toFixed(3)} mm`;
  data.robots.forEach((r, i) => r.joints.forEach((j, n) => {
    const tr = jointRows[i][n];
    const q = r.q[k][n], qd = r.qd[k][n];
    tr.querySelector('.q').textContent = fmt(q);
    tr.querySelector('.qd').textContent = fmt(qd);
    if (r.qdd) tr.querySelector('.qdd').textContent = fmt(r.qdd[k][n], 2);
    const v = j.max_velocity, a = j.max_acceleration;
    const bars = [['.bar:not(.speed):not(.accel)', bar(q, j.lower, j.upper)], ['.bar.speed', bar(qd, v === null ? null : -v, v)]];
    if (r.qdd) bars.push(['.bar.accel', bar(r.qdd[k][n], a === null ? null : -a, a)]);
    for (const [sel, b] of bars) {
      const div = tr.querySelector(sel);
      div.firstChild.style.left = `${b.left}%`;
      div.classList.toggle('over', b.over);
      div.classList.toggle('unbounded', !b.known);
    }
  }));
}

// Clearance over time: drawn once, with a marker at the current sample; a click scrubs.
const plot = el('clearance-plot');
const plotValues = data.closest.clearance;
const finite = plotValues.filter((c) => c !== null);
plot.hidden = finite.length === 0;
function drawPlot(k) {
  if (plot.hidden) return;
  const g = plot.getContext('2d'), w = plot.width, h = plot.height;
  const hi = Math.max(...finite, data.safety_distance), lo = Math.min(...finite, 0, data.safety_distance);
  const y = (c) => h - 4 - (h - 8) * (c - lo) / Math.max(hi - lo, 1e-9);
  const x = (i) => (K > 1 ? (w - 2) * i / (K - 1) + 1 : w / 2);
  g.clearRect(0, 0, w, h);
  g.strokeStyle = '#d62728'; g.setLineDash([4, 3]); g.beginPath();
  g.moveTo(0, y(data.safety_distance)); g.lineTo(w, y(data.safety_distance)); g.stroke();
  g.setLineDash([]); g.strokeStyle = '#1d2129'; g.beginPath();
  plotValues.forEach((c, i) => { if (c !== null) g.lineTo(x(i), y(c)); });
  g.stroke();
  g.strokeStyle = '#4e79a7'; g.beginPath(); g.moveTo(x(k), 0); g.lineTo(x(k), h); g.stroke();
  g.fillStyle = '#5b6270'; g.font = '10px sans-serif';
  g.fillText(`${(1e3 * hi).toFixed(1)} mm`, 4, 11);
  g.fillText(`${(1e3 * lo).toFixed(1)} mm`, 4, h - 3);
}
plot.addEventListener('click', (e) => {
  const r = plot.getBoundingClientRect();
  const k = Math.round(((e.clientX - r.left) / r.width) * (K - 1));
  const kk = Math.min(K - 1, Math.max(0, k));
  simTime = data.t[kk];
  showSample(kk);
});

function clearanceClass(c) {
  if (c === null) return 'none';
  if (c < data.safety_distance) return 'danger';
  return c < data.influence_distance ? 'near' : 'far';
}
const CLEARANCE_COLOURS = { danger: 0xd62728, near: 0xff9f1c, far: 0x2ca02c, none: 0x2ca02c };

// ---- one sample -----------------------------------------------------------------------
let current = -1;
let highlighted = [];
function showSample(k) {
  current = k;
  if (data.poses.length) data.shapes.forEach((s, i) => { if (!s.static) setPose(shapeMeshes[i], data.poses[k][i]); });
  visualMeshes.forEach((m, i) => setPose(m, data.visual_poses[k][i]));
  data.robots.forEach((r, i) => {
    const pts = data.skeletons[k][i];
    skeletons[i].balls.forEach((b, j) => b.position.set(...pts[j]));
    skeletons[i].rods.forEach((m, j) => rod(m, pts[j], pts[j + 1], jointRadius));
    setPose(toolAxes[i], data.tools[k][i]);
  });
  if (objectAxes) setPose(objectAxes, data.object[k]);
  const c = data.closest.clearance[k];
  const pair = data.closest.pair[k];
  for (const m of highlighted) m.material.emissive.setHex(0x000000);
  highlighted = [];
  const on = c !== null && pair !== null;
  for (const m of [closestRod, witnessA, witnessB]) m.visible = on;
  if (on) {
    const w = Math.max(0.0025 * size, 0.001);
    closestRod.material.color.setHex(CLEARANCE_COLOURS[clearanceClass(c)]);
    rod(closestRod, data.closest.a[k], data.closest.b[k], w * 0.6);
    closestRod.visible = true;
    witnessA.position.set(...data.closest.a[k]);
    witnessB.position.set(...data.closest.b[k]);
    witnessA.scale.setScalar(w * 1.6);
    witnessB.scale.setScalar(w * 1.6);
    for (const name of pair) {
      const i = data.shapes.findIndex((s) => s.name === name);
      if (i >= 0) { shapeMeshes[i].material.emissive.setHex(0x3a1a00); highlighted.push(shapeMeshes[i]); }
    }
  }
  el('time').value = String(k);
  el('time-readout').textContent = `t = ${data.t[k].toFixed(3)} s / ${data.t[K - 1].toFixed(3)} s · sample ${data.sample_index[k] + 1}/${data.sample_total}`;
  updatePanel(k);
  drawPlot(k);
  dirty = true;
}

// ---- timeline -------------------------------------------------------------------------
let playing = false;
let simTime = data.t[0];
let last = null;
let speed = 1;
const slider = el('time');
slider.max = String(K - 1);
const speedSelect = el('speed');
for (const s of SPEEDS) speedSelect.add(new Option(`${s}×`, String(s), s === 1, s === 1));
speedSelect.addEventListener('change', () => { speed = Number(speedSelect.value); });

function sampleAt(time) {
  let lo = 0, hi = K - 1; // last sample with t ≤ time
  while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (data.t[mid] <= time + 1e-12) lo = mid; else hi = mid - 1; }
  return lo;
}
function setPlaying(on) {
  playing = on && K > 1;
  if (playing && current >= K - 1) simTime = data.t[0];
  last = null;
  el('play').textContent = playing ? '❚❚ pause' : '▶ play';
}
el('play').addEventListener('click', () => setPlaying(!playing));
slider.addEventListener('input', () => { const k = Number(slider.value); simTime = data.t[k]; showSample(k); });
window.addEventListener('keydown', (e) => { if (e.code === 'Space' && e.target === document.body) { e.preventDefault(); setPlaying(!playing); } });

// ---- render loop (renders only when something changed) --------------------------------
let dirty = true;
controls.addEventListener('change', () => { dirty = true; });
function resize() {
  const w = Math.max(view.clientWidth, 1), h = Math.max(view.clientHeight, 1);
  renderer.setSize(w, h);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  dirty = true;
}
new ResizeObserver(resize).observe(view);
function frame(now) {
  if (playing) {
    if (last !== null) simTime += ((now - last) / 1000) * speed;
    last = now;
    const k = sampleAt(simTime);
    if (k !== current) showSample(k);
    if (simTime >= data.t[K - 1]) setPlaying(false);
  }
  if (dirty) { renderer.render(scene, camera); dirty = false; }
  requestAnimationFrame(frame);
}

// The floor grid lies just under everything drawn at the first, middle and last samples.
const extent = new THREE.Box3();
for (const k of [0, K >> 1, K - 1]) { showSample(k); scene.updateMatrixWorld(true); extent.union(new THREE.Box3().setFromObject(moving)); }
for (const m of shapeMeshes) if (m.parent === scene) extent.union(new THREE.Box3().setFromObject(m));
grid.position.set(Math.round(centre.x * 10) / 10, Math.round(centre.y * 10) / 10, Math.min(0, extent.min.z - 0.02 * size));
if (visuals.length) {
  const toggle = el('show-collision');
  el('collision-toggle').hidden = false;
  toggle.addEventListener('change', () => showCollisionShapes(toggle.checked));
  showCollisionShapes(false);
}
camera.position.copy(centre).add(new THREE.Vector3(1.1, -1.6, 0.9).normalize().multiplyScalar(1.25 * size));
camera.near = size / 200;
camera.far = size * 20;
controls.target.copy(centre);
controls.update();
resize();
showSample(0);
renderer.render(scene, camera);
requestAnimationFrame(frame);

// ---- hooks for tests and scripts ------------------------------------------------------
function screenBox(samples) {
  // Pixel box (CSS px, canvas origin) of every visible moving thing (and tinted pair
  // shape) at the given samples: each object's own bounding box corners, projected.
  const keep = current;
  const out = new THREE.Box2(new THREE.Vector2(Infinity, Infinity), new THREE.Vector2(-Infinity, -Infinity));
  const w = view.clientWidth, h = view.clientHeight;
  const add = (obj) => {
    if (!obj.geometry) return;
    if (!obj.geometry.boundingBox) obj.geometry.computeBoundingBox();
    const b = obj.geometry.boundingBox;
    for (const x of [b.min.x, b.max.x]) for (const y of [b.min.y, b.max.y]) for (const z of [b.min.z, b.max.z]) {
      const p = new THREE.Vector3(x, y, z).applyMatrix4(obj.matrixWorld).project(camera);
      out.expandByPoint(new THREE.Vector2((p.x + 1) * w / 2, (1 - p.y) * h / 2));
    }
  };
  for (const k of samples) {
    showSample(k);
    scene.updateMatrixWorld(true);
    moving.traverseVisible(add);
    highlighted.forEach(add);
  }
  showSample(keep);
  return { left: out.min.x, top: out.min.y, right: out.max.x, bottom: out.max.y };
}
window.kdqpViewer = { count: K, sample: () => current, show: showSample, play: setPlaying, screenBox };
document.body.dataset.ready = '1';
