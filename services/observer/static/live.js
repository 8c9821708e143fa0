// The live page: the newest frame with its lumens and vanishing point, the fused trajectory in 3D,
// the status of every service, and speed and insertion over the last minute.
//
// Frames come over a WebSocket, one at a time: the page asks for the next one ("next") only once
// it has drawn the last, so a slow page gets fewer frames, never a queue of old ones, and never
// slows the observer. The token travels as the WebSocket's second subprotocol (a browser cannot
// set an Authorization header on a WebSocket) and as a bearer header on /health and /trajectory.
import * as THREE from "three";
import { OrbitControls } from "/live/assets/vendor/three/OrbitControls.js";

const params = new URLSearchParams(location.search);
if (params.has("token")) {
  sessionStorage.setItem("bronchovo-token", params.get("token"));
  params.delete("token");
  history.replaceState(null, "", location.pathname + (params.toString() ? "?" + params : ""));
}
const token = sessionStorage.getItem("bronchovo-token");
const authHeaders = token ? { Authorization: "Bearer " + token } : {};

const $ = (id) => document.getElementById(id);
const video = $("video");
const ctx = video.getContext("2d");
const stats = { shown: 0, arrivals: [], latencies: [], drawnAt: [] };
window.bronchovoLive = stats; // read by the browser tests

// --- the 3D view ------------------------------------------------------------------------------
const sceneEl = $("scene");
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
sceneEl.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x151515);
const camera = new THREE.PerspectiveCamera(50, 1, 0.1, 5000);
camera.up.set(1, 0, 0); // world x is along the trachea, toward the lungs
camera.position.set(-20, 25, 40);
const controls = new OrbitControls(camera, renderer.domElement);
scene.add(new THREE.AxesHelper(20));
// Drawn when something changed, not at the display's rate: in software WebGL (a cart PC without a
// GPU, or a headless browser) a continuous render loop costs the CPU the pipeline needs.
let renderPending = false;
function requestRender() {
  if (renderPending) return;
  renderPending = true;
  requestAnimationFrame(() => {
    renderPending = false;
    renderer.render(scene, camera);
  });
}
controls.addEventListener("change", requestRender);
requestRender();
const MAX_POINTS = 20000;
function trajectoryLine(color) {
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(MAX_POINTS * 3), 3));
  geometry.setDrawRange(0, 0);
  const line = new THREE.Line(geometry, new THREE.LineBasicMaterial({ color }));
  line.frustumCulled = false;
  scene.add(line);
  return line;
}
// With an airway map the view is the map's frame: the airway and the tip in it. Without one it is
// the VO's world: the fused path (blue), the VO's (grey) and the truth's (green) when there is one.
const fused = trajectoryLine(0x40c0ff);
const voLine = trajectoryLine(0x909090);
const truthLine = trajectoryLine(0x40ff80);
const tip = new THREE.Mesh(new THREE.SphereGeometry(1.0), new THREE.MeshBasicMaterial({ color: 0xffa040 }));
scene.add(tip);
let lastSeq = -1;
let inMap = false;
stats.trajectoryPoints = 0;
stats.airwayBranches = 0;
function extend(line, p) {
  const n = line.geometry.drawRange.count;
  if (n >= MAX_POINTS || !p) return n;
  line.geometry.attributes.position.setXYZ(n, p[0], p[1], p[2]);
  line.geometry.attributes.position.needsUpdate = true;
  line.geometry.setDrawRange(0, n + 1);
  return n + 1;
}
async function loadAirway() {
  const r = await fetch("/live/airway", { headers: authHeaders });
  if (!r.ok) return; // 404: no map
  const airway = await r.json();
  const material = new THREE.LineBasicMaterial({ color: 0x8080a0 });
  for (const b of airway.branches) {
    const points = b.points_mm.map(([x, y, z]) => new THREE.Vector3(x, y, z));
    scene.add(new THREE.Line(new THREE.BufferGeometry().setFromPoints(points), material));
  }
  stats.airwayBranches = airway.branches.length;
  requestRender();
  inMap = true;
  fused.geometry.setDrawRange(0, 0); // any points so far were in the world frame
  stats.trajectoryPoints = 0;
}
loadAirway();
function addPoint(p) {
  stats.trajectoryPoints = extend(fused, p);
  // The view follows the tip, keeping the angle and distance the user chose.
  const delta = new THREE.Vector3(p[0], p[1], p[2]).sub(tip.position);
  tip.position.set(p[0], p[1], p[2]);
  camera.position.add(delta);
  controls.target.copy(tip.position);
  controls.update();
  requestRender();
}
function resize() {
  const w = sceneEl.clientWidth, h = Math.max(320, sceneEl.clientHeight);
  renderer.setSize(w, h);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  requestRender();
}
window.addEventListener("resize", resize);
resize();

// --- speed and insertion over the last minute --------------------------------------------------
const history60 = []; // [t_s, speed_mm_s, insertion_mm]
let insertion = 0, lastPos = null;
function plot() {
  const c = $("plot"), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  if (history60.length < 2) return;
  const t1 = history60[history60.length - 1][0], t0 = t1 - 60;
  const series = [[1, "#40c0ff", "speed mm/s"], [2, "#ffa040", "insertion mm"]];
  series.forEach(([k, color, name], i) => {
    const vals = history60.map((r) => r[k]);
    const lo = Math.min(...vals), hi = Math.max(...vals, lo + 1e-6);
    g.strokeStyle = color;
    g.beginPath();
    history60.forEach((r, j) => {
      const x = ((r[0] - t0) / 60) * c.width, y = c.height - 8 - ((r[k] - lo) / (hi - lo)) * (c.height - 24);
      j ? g.lineTo(x, y) : g.moveTo(x, y);
    });
    g.stroke();
    g.fillStyle = color;
    g.fillText(`${name} ${vals[vals.length - 1].toFixed(1)} (${lo.toFixed(1)} to ${hi.toFixed(1)})`, 8 + i * 260, 12);
  });
}

// --- frames -----------------------------------------------------------------------------------
function drawOverlay(header) {
  ctx.lineWidth = 2;
  ctx.font = "11px sans-serif";
  for (const [x1, y1, x2, y2, id] of header.lumens || []) {
    ctx.strokeStyle = "#40ff80";
    ctx.strokeRect(x1, y1, x2 - x1, y2 - y1);
    ctx.fillStyle = "#40ff80";
    ctx.fillText(String(id), x1 + 2, y1 + 11);
  }
  const vp = header.vanishing_point_px;
  if (vp) {
    ctx.strokeStyle = "#ff4040";
    ctx.beginPath();
    ctx.moveTo(vp[0] - 8, vp[1]); ctx.lineTo(vp[0] + 8, vp[1]);
    ctx.moveTo(vp[0], vp[1] - 8); ctx.lineTo(vp[0], vp[1] + 8);
    ctx.stroke();
  }
}

function showState(state) {
  if (!state) return;
  const pill = $("status");
  pill.textContent = state.status;
  pill.className = "pill " + state.status;
  $("pose-age").textContent = (Date.now() - state.stamp_ns / 1e6).toFixed(0);
  if (state.seq !== lastSeq) {
    lastSeq = state.seq;
    const p = inMap && state.map ? state.map.position_mm : state.position_mm;
    addPoint(p);
    if (lastPos) insertion += Math.hypot(p[0] - lastPos[0], p[1] - lastPos[1], p[2] - lastPos[2]) * Math.sign(state.speed_mm_s || 1);
    lastPos = p;
    history60.push([state.stamp_ns / 1e9, state.speed_mm_s, insertion]);
    while (history60.length && history60[0][0] < state.stamp_ns / 1e9 - 60) history60.shift();
    plot();
  }
  const m = state.map;
  $("branch").textContent = m
    ? `${m.label} (${(100 * m.confidence).toFixed(0)} %)` +
      (m.target_distance_mm != null ? `, target ${m.target_distance_mm.toFixed(0)} mm` : "")
    : "";
}

async function onFrame(data) {
  const view = new DataView(data);
  const n = view.getUint32(0);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(data, 4, n)));
  const jpeg = new Blob([new Uint8Array(data, 4 + n)], { type: "image/jpeg" });
  const bitmap = await createImageBitmap(jpeg);
  if (video.width !== header.width || video.height !== header.height) {
    video.width = header.width;
    video.height = header.height;
  }
  ctx.drawImage(bitmap, 0, 0);
  drawOverlay(header);
  const now = Date.now();
  stats.shown += 1;
  stats.lastSeq = header.seq;
  stats.latencies.push(now - header.stamp_ns / 1e6);
  stats.drawnAt.push(now);
  stats.arrivals.push(now);
  while (stats.arrivals.length > 30) stats.arrivals.shift();
  $("frame-seq").textContent = header.seq;
  $("frames-shown").textContent = stats.shown;
  $("latency").textContent = stats.latencies[stats.latencies.length - 1].toFixed(0);
  if (stats.arrivals.length > 1) {
    const span = (stats.arrivals[stats.arrivals.length - 1] - stats.arrivals[0]) / 1000;
    $("rate").textContent = ((stats.arrivals.length - 1) / span).toFixed(1);
  }
  showState(header.state);
  if (!inMap) {
    extend(voLine, header.vo_position_mm);
    extend(truthLine, header.truth_position_mm);
  }
}

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  // A subprotocol is an HTTP token: one with "/", "+" or "=" goes in the query instead.
  const asProtocol = token && /^[A-Za-z0-9\-._~]+$/.test(token);
  const query = token && !asProtocol ? "?token=" + encodeURIComponent(token) : "";
  const ws = new WebSocket(`${scheme}://${location.host}/live/ws${query}`, asProtocol ? ["bearer", token] : []);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => ws.send("next");
  ws.onmessage = async (event) => {
    await onFrame(event.data);
    if (ws.readyState === WebSocket.OPEN) ws.send("next");
  };
  ws.onclose = () => {
    $("status").textContent = "disconnected";
    $("status").className = "pill closed";
    setTimeout(connect, 1000);
  };
}
connect();

// --- every service's liveliness and drops, once a second ---------------------------------------
async function health() {
  try {
    const r = await fetch("/health", { headers: authHeaders });
    if (!r.ok) throw new Error(r.status);
    const h = await r.json();
    $("services").innerHTML = Object.entries(h.services)
      .map(([name, s]) => {
        const streams = (s.stats && s.stats.streams) || {};
        const dropped = Object.values(streams).reduce((sum, c) => sum + (c.dropped || 0), 0);
        return `<span class="svc ${s.alive ? "" : "down"}">${name}${dropped ? " (" + dropped + " dropped)" : ""}</span>`;
      })
      .join("");
  } catch (e) {
    $("services").textContent = "health unavailable";
  }
}
setInterval(health, 1000);
health();
