// pcground annotate: a small canvas front end for the flood annotation server (no libraries).
"use strict";

const app = {
  ready: false, n: 0, nRings: 1, pts: null, labels: null, seeds: new Set(),
  view: { scale: 8, cx: 0, cy: 0 }, bevXY: null, riXY: null, painting: false,
  lastSaved: null,
};
window.app = app;

const $ = (id) => document.getElementById(id);
const bev = $("bev"), ri = $("ri");

function status(msg) { $("status").textContent = msg; }

const tokenTag = document.querySelector('meta[name="pcground-token"]');
const token = tokenTag ? tokenTag.content : "";

async function api(path, body) {
  const opts = body === undefined ? {} :
    { method: "POST",
      headers: { "Content-Type": "application/json", "X-Pcground-Token": token },
      body: JSON.stringify(body) };
  const r = await fetch(path, opts);
  if (!r.ok) { const t = await r.text(); throw new Error(`${path}: ${r.status} ${t}`); }
  return r;
}

async function load() {
  const meta = await (await api("api/meta")).json();
  app.meta = meta; app.n = meta.n; app.nRings = Math.max(1, meta.n_rings);
  $("t1").value = meta.t1; $("t2").value = meta.t2;
  app.pts = new Float32Array(await (await api("api/points")).arrayBuffer());
  app.labels = new Int8Array(await (await api("api/labels")).arrayBuffer());
  resize();
  app.ready = true;
  status(`${meta.file}: ${app.n} points`);
  countStatus();
}

function resize() {
  const w = window.innerWidth;
  bev.width = w; bev.height = Math.max(300, Math.round(window.innerHeight * 0.62));
  ri.width = w; ri.height = Math.max(120, Math.round(window.innerHeight * 0.25));
  draw();
}

function colour(i) {
  if (app.seeds.has(i)) return [255, 160, 0];
  const l = app.labels[i];
  if (l === 1) return [60, 200, 80];
  if (l === -1) return [90, 90, 140];
  return [150, 150, 150];
}

function draw() {
  if (!app.pts) return;
  drawBev(); drawRi();
}

// Project every point with `project(i) -> [sx, sy]` (NaN: skip), remember the screen
// positions for painting, and draw one pixel per point coloured by its label.
function drawPoints(canvas, project) {
  const ctx = canvas.getContext("2d"), W = canvas.width, H = canvas.height;
  const img = ctx.createImageData(W, H), d = img.data, n = app.n;
  const xy = new Float32Array(2 * n);
  for (let i = 0; i < n; i++) {
    const [sx, sy] = project(i);
    xy[2 * i] = sx; xy[2 * i + 1] = sy;
    const ix = sx | 0, iy = sy | 0;
    if (!isFinite(sx) || ix < 0 || iy < 0 || ix >= W || iy >= H) continue;
    const c = colour(i), k = 4 * (iy * W + ix);
    d[k] = c[0]; d[k + 1] = c[1]; d[k + 2] = c[2]; d[k + 3] = 255;
  }
  ctx.putImageData(img, 0, 0);
  return xy;
}

function drawBev() {
  const v = app.view, p = app.pts, W = bev.width, H = bev.height;
  // screen: forward (x) up, left (y) to the left
  app.bevXY = drawPoints(bev, (i) => [W / 2 - (p[4 * i + 1] - v.cy) * v.scale,
                                      H / 2 - (p[4 * i] - v.cx) * v.scale]);
}

function drawRi() {
  const p = app.pts, R = app.nRings, W = ri.width, H = ri.height;
  app.riXY = drawPoints(ri, (i) => [(0.5 - Math.atan2(p[4 * i + 1], p[4 * i]) / (2 * Math.PI)) * W,
                                    (p[4 * i + 3] + 0.5) / R * H]);
}

function paintAt(xy, mx, my) {
  const r = +$("brush").value, r2 = r * r;
  let added = 0;
  for (let i = 0; i < app.n; i++) {
    const dx = xy[2 * i] - mx, dy = xy[2 * i + 1] - my;
    if (dx * dx + dy * dy <= r2 && !app.seeds.has(i)) { app.seeds.add(i); added++; }
  }
  return added;
}

function mode() { return $("mode-remove").checked ? "remove" : "add"; }

async function flood() {
  if (!app.seeds.size) { status("no seeds: paint on the ground first"); return; }
  const body = { seeds: Array.from(app.seeds), mode: mode(),
                 t1: +$("t1").value, t2: +$("t2").value };
  const r = await api("api/flood", body);
  app.labels = new Int8Array(await r.arrayBuffer());
  app.seeds.clear();
  draw(); countStatus();
}

async function undo() {
  const r = await api("api/undo", {});
  app.labels = new Int8Array(await r.arrayBuffer());
  draw(); countStatus();
}

async function save() {
  const res = await (await api("api/save", {})).json();
  app.lastSaved = res;
  status(`saved ${res.ground} ground points to ${res.path}`);
}

function countStatus() {
  let g = 0;
  for (let i = 0; i < app.n; i++) if (app.labels[i] === 1) g++;
  status(`${app.meta.file}: ${app.n} points, ${g} ground, ${app.seeds.size} seeds`);
}

function attach(canvas, getXY, pannable) {
  let pan = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("mousedown", (e) => {
    if (pannable && (e.button === 2 || e.shiftKey)) {
      pan = { x: e.offsetX, y: e.offsetY, cx: app.view.cx, cy: app.view.cy }; return;
    }
    if (e.button !== 0) return;
    app.painting = true;
    paintAt(getXY(), e.offsetX, e.offsetY); draw();
  });
  canvas.addEventListener("mousemove", (e) => {
    if (pan) {
      app.view.cx = pan.cx + (e.offsetY - pan.y) / app.view.scale;
      app.view.cy = pan.cy - (e.offsetX - pan.x) / app.view.scale;
      draw(); return;
    }
    if (app.painting && paintAt(getXY(), e.offsetX, e.offsetY)) draw();
  });
  const up = async () => {
    pan = null;
    if (!app.painting) return;
    app.painting = false; countStatus();
    if ($("auto").checked) await flood();
  };
  canvas.addEventListener("mouseup", up);
  canvas.addEventListener("mouseleave", up);
  if (pannable) {
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      app.view.scale *= e.deltaY < 0 ? 1.2 : 1 / 1.2;
      app.view.scale = Math.min(200, Math.max(0.5, app.view.scale));
      draw();
    }, { passive: false });
  }
}

attach(bev, () => app.bevXY, true);
attach(ri, () => app.riXY, false);
$("flood").onclick = () => flood().catch((e) => status(e.message));
$("clear").onclick = () => { app.seeds.clear(); draw(); countStatus(); };
$("undo").onclick = () => undo().catch((e) => status(e.message));
$("save").onclick = () => save().catch((e) => status(e.message));
window.addEventListener("resize", resize);
window.addEventListener("keydown", (e) => {
  if (e.target.tagName === "INPUT") return;
  if (e.key === "f") flood().catch((x) => status(x.message));
  if (e.key === "z") undo().catch((x) => status(x.message));
  if (e.key === "s") save().catch((x) => status(x.message));
  if (e.key === "c") { app.seeds.clear(); draw(); countStatus(); }
});
load().catch((e) => status("load failed: " + e.message));
