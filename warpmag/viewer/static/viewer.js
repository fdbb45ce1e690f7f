// warpmag viewer: plain WebGL2, no libraries, nothing fetched from outside the local server.
//
// Every filing is one quad (two triangles, filings.vert) whose fragment shader ray-casts the
// ellipsoid (filings.frag): one non-instanced draw call for all filings, the vertex shader
// fetching the filing's data from textures (filings.vert says why not instancing), and camera
// motion costs no per-filing work on the CPU (only uniforms change). Frames arrive as compact
// binary (/api/frame/K, laid out as warpmag/viewer/frames.py says), are cached here, and are
// uploaded to the GPU once when shown.
//
// URL parameters: view=top|oblique (the offline renderer's cameras), width, height (a fixed
// drawing buffer, e.g. to compare with `warpmag render`), frame, color=iron|alignment|inplane|field,
// lines=1, points=1 (small filings as point sprites, filings.vert says when), quads=rect (axis-aligned
// quads instead of quads along the silhouette's axes), texshift=K (data textures 2^K texels wide), or an explicit camera eye=x,y,z&target=x,y,z&up=x,y,z&fov=DEG (or ortho=HEIGHT_M).

"use strict";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);

// ---- small vector helpers ------------------------------------------------------------------
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const len = (a) => Math.hypot(a[0], a[1], a[2]);
const unit = (a) => scale(a, 1 / len(a));
function rotate(v, axis, ang) { // Rodrigues
  const k = unit(axis), c = Math.cos(ang), s = Math.sin(ang);
  return add(add(scale(v, c), scale(cross(k, v), s)), scale(k, dot(k, v) * (1 - c)));
}

// ---- state ---------------------------------------------------------------------------------
const V = {
  ready: false, shownFrame: -1, frames: 0, particles: 0, scene: null, camera: null, home: null,
  colorMode: params.get("color") || "iron", show: { filings: true, scene: true, lines: params.get("lines") === "1" },
  glErrors: [], errors: [], firstFrameMs: null, lastDrawMs: null, cacheBytes: 0, indexCount: 0,
  playing: false, fps: 8, follow: true, forceQuads: params.get("points") !== "1",
  orientedQuads: params.get("quads") !== "rect",
};
window.warpmagViewer = V;
const cache = new Map(); // frame index -> {header, buf}
const CACHE_LIMIT = 768 * 1024 * 1024; // bytes of frames kept in memory

function status(msg, isError = false) {
  const el = $("status");
  el.hidden = !msg;
  el.textContent = msg || "";
  el.classList.toggle("error", isError);
  if (isError && msg) V.errors.push(msg);
}

async function getJSON(url) {
  const r = await fetch(url);
  let body = null;
  try { body = await r.json(); } catch (e) { body = null; }
  if (!r.ok) throw new Error((body && body.error) || `${url}: HTTP ${r.status}`);
  return body;
}

async function getBinary(url) {
  const r = await fetch(url);
  if (!r.ok) {
    let msg = null;
    try { msg = (await r.json()).error; } catch (e) { msg = null; }
    throw new Error(msg || `${url}: HTTP ${r.status}`);
  }
  return r.arrayBuffer();
}

// ---- GL set-up -----------------------------------------------------------------------------
const canvas = $("view");
const gl = canvas.getContext("webgl2", { antialias: false, alpha: false, depth: true, preserveDrawingBuffer: false, powerPreference: "high-performance" });

// ---- a lost WebGL context ------------------------------------------------------------------
// The browser may take the context away at any time (its GPU process restarted or was stopped
// by its watchdog, too many pages hold contexts, a driver reset); every program, buffer and
// texture goes with it. The page asks for it back (preventDefault) and, once it is restored,
// loads itself again: the URL keeps the view and frame. Losses are counted per tab for a minute
// so that a context that keeps being lost ends in a message instead of reloading for ever.
const LOSSES_KEY = "warpmag.contextLosses";
function recentLosses() {
  let t = [];
  try { t = JSON.parse(sessionStorage.getItem(LOSSES_KEY) || "[]"); } catch (e) { t = []; }
  return t.filter((x) => Date.now() - x < 60000);
}
V.contextRestores = recentLosses().length;
canvas.addEventListener("webglcontextlost", (ev) => {
  ev.preventDefault(); // without it the browser never gives the context back
  V.contextLost = true;
  status("the browser took the WebGL context away; waiting for it to give it back");
}, false);
canvas.addEventListener("webglcontextrestored", () => {
  const t = recentLosses();
  t.push(Date.now());
  sessionStorage.setItem(LOSSES_KEY, JSON.stringify(t));
  if (t.length > 3) {
    status(`the browser took the WebGL context away ${t.length} times within a minute; reload the page to try again`, true);
    return;
  }
  location.reload();
}, false);
const contextLost = () => gl && gl.isContextLost();

function checkGL(where) {
  if (contextLost()) return; // getError reports the loss itself; the handlers above deal with it
  const e = gl.getError();
  if (e !== gl.NO_ERROR) {
    const msg = `WebGL error 0x${e.toString(16)} after ${where}`;
    V.glErrors.push(msg);
    console.error(msg);
  }
}

async function loadShader(name) {
  const r = await fetch(`/static/shaders/${name}`);
  if (!r.ok) throw new Error(`shader ${name}: HTTP ${r.status}`);
  return r.text();
}

function compile(type, src, name) {
  const sh = gl.createShader(type);
  gl.shaderSource(sh, src);
  gl.compileShader(sh);
  if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) throw new Error(`shader ${name}: ${gl.getShaderInfoLog(sh)}`);
  return sh;
}

async function program(vsName, fsName, common, defines = "") {
  const head = "#version 300 es\nprecision highp float;\nprecision highp int;\n" + defines;
  const [vs, fs] = await Promise.all([loadShader(vsName), loadShader(fsName)]);
  const p = gl.createProgram();
  gl.attachShader(p, compile(gl.VERTEX_SHADER, head + common + vs, vsName));
  gl.attachShader(p, compile(gl.FRAGMENT_SHADER, head + "#define FRAGMENT 1\n" + common + fs, fsName));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(`program ${vsName}+${fsName}: ${gl.getProgramInfoLog(p)}`);
  const u = {};
  const n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
  for (let i = 0; i < n; i++) {
    const info = gl.getActiveUniform(p, i);
    const key = info.name.replace(/\[0\]$/, "");
    u[key] = gl.getUniformLocation(p, info.name);
  }
  return { p, u };
}

const P = {}; // programs
const B = {}; // buffers
const T = {}; // textures of the filings' data, one texel a filing (filings.vert: TEX_SHIFT)
const TEX_SHIFT = Math.min(12, Math.max(0, Math.trunc(Number(params.get("texshift") || 11)) || 0)); // ?texshift=K: 2^K wide (tests)
const TEX_W = 1 << TEX_SHIFT;
const TEX_UNITS = ["pos", "quat", "axes", "value"];
let filingsVAO = null, primsVAO = null, linesVAO = null, emptyVAO = null;
let lineRuns = []; // [first, count] per field line
let lineZ = 0;
let shownHeader = null;

const CUBE = new Float32Array([
  // 12 triangles of the cube [-1, 1]^3, counter-clockwise seen from outside
  -1, -1, 1, 1, -1, 1, 1, 1, 1, -1, -1, 1, 1, 1, 1, -1, 1, 1,
  1, -1, -1, -1, -1, -1, -1, 1, -1, 1, -1, -1, -1, 1, -1, 1, 1, -1,
  -1, -1, -1, -1, -1, 1, -1, 1, 1, -1, -1, -1, -1, 1, 1, -1, 1, -1,
  1, -1, 1, 1, -1, -1, 1, 1, -1, 1, -1, 1, 1, 1, -1, 1, 1, 1,
  -1, 1, 1, 1, 1, 1, 1, 1, -1, -1, 1, 1, 1, 1, -1, -1, 1, -1,
  -1, -1, -1, 1, -1, -1, 1, -1, 1, -1, -1, -1, 1, -1, 1, -1, -1, 1,
]);

async function initGL() {
  if (!gl) throw new Error("this browser has no WebGL2");
  const common = await loadShader("common.glsl");
  const tex = `#define TEX_SHIFT ${TEX_SHIFT}\n`;
  const [f, fp, pr, bg, ln] = await Promise.all([
    program("filings.vert", "filings.frag", common, tex),
    V.forceQuads ? null : program("filings.vert", "filings.frag", common, tex + "#define POINTS 1\n"), // only for ?points=1
    program("prims.vert", "prims.frag", common),
    program("background.vert", "background.frag", common),
    program("lines.vert", "lines.frag", common),
  ]);
  Object.assign(P, { filings: f, filingPoints: fp, prims: pr, background: bg, lines: ln });
  for (const prog of [f, fp].filter(Boolean)) { // texture units of the filings' data (bindFilingTextures)
    gl.useProgram(prog.p);
    TEX_UNITS.forEach((name, unit) => gl.uniform1i(prog.u[`u_${name}Tex`], unit));
  }
  gl.useProgram(null);
  V.pointLimit = gl.getParameter(gl.ALIASED_POINT_SIZE_RANGE)[1];
  for (const name of ["cube", "lines", "index"]) B[name] = gl.createBuffer();
  for (const name of ["pos", "quat", "axes", "alignment", "inplane", "field"]) {
    T[name] = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, T[name]);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
  }
  filingsVAO = gl.createVertexArray(); // no attributes: filings.vert pulls from the textures
  primsVAO = gl.createVertexArray();
  gl.bindVertexArray(primsVAO);
  gl.bindBuffer(gl.ARRAY_BUFFER, B.cube);
  gl.bufferData(gl.ARRAY_BUFFER, CUBE, gl.STATIC_DRAW);
  gl.enableVertexAttribArray(0);
  gl.vertexAttribPointer(0, 3, gl.FLOAT, false, 0, 0);
  linesVAO = gl.createVertexArray();
  emptyVAO = gl.createVertexArray();
  gl.bindVertexArray(null);
  checkGL("set-up");
}

// n values of `comps` components (float32 or float16) into a TEX_W-wide texture, row by row
function uploadTexture(tex, data, n, comps, f16) {
  const [internal, format] = {
    1: [f16 ? gl.R16F : gl.R32F, gl.RED], 3: [f16 ? gl.RGB16F : gl.RGB32F, gl.RGB], 4: [f16 ? gl.RGBA16F : gl.RGBA32F, gl.RGBA],
  }[comps];
  const type = f16 ? gl.HALF_FLOAT : gl.FLOAT;
  const full = Math.floor(n / TEX_W), rest = n - full * TEX_W;
  gl.bindTexture(gl.TEXTURE_2D, tex);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.texImage2D(gl.TEXTURE_2D, 0, internal, TEX_W, Math.max(1, full + (rest > 0)), 0, format, type, null);
  if (full) gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, TEX_W, full, format, type, data, 0);
  if (rest) gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, full, rest, 1, format, type, data, full * TEX_W * comps);
  gl.bindTexture(gl.TEXTURE_2D, null);
}

function sectionTexture(e, name, tex) {
  const s = e.header.sections[name], n = e.header.count, f16 = s.dtype === "f16";
  const data = f16 ? new Uint16Array(e.buf, s.offset, s.components * n) : new Float32Array(e.buf, s.offset, s.components * n);
  uploadTexture(tex, data, n, s.components, f16);
}

function bindFilingTextures() {
  const tex = { pos: T.pos, quat: T.quat, axes: T.axes, value: V.colorMode === "iron" ? T.alignment : T[V.colorMode] };
  TEX_UNITS.forEach((name, unit) => {
    gl.activeTexture(gl.TEXTURE0 + unit);
    gl.bindTexture(gl.TEXTURE_2D, tex[name]);
  });
  gl.activeTexture(gl.TEXTURE0);
}

// ---- camera --------------------------------------------------------------------------------
function cameraFrame(cam) {
  const f = unit(sub(cam.target, cam.position));
  const r = unit(cross(f, cam.up));
  const u = cross(r, f);
  const aspect = canvas.width / canvas.height;
  const hh = cam.ortho_height != null ? 0.5 * cam.ortho_height : Math.tan((cam.fov_deg * Math.PI) / 360);
  return { f, r, u, half: [hh * aspect, hh], ortho: cam.ortho_height != null };
}

function sceneBox() {
  const [lo, hi] = V.scene.bounds.map((v) => v.slice());
  if (shownHeader && shownHeader.bounds) {
    const [plo, phi] = shownHeader.bounds;
    for (let k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], plo[k] - V.maxAxis); hi[k] = Math.max(hi[k], phi[k] + V.maxAxis); }
  }
  return [lo, hi];
}

function depthRange(cam, fr) {
  const [lo, hi] = sceneBox();
  let dmin = Infinity, dmax = -Infinity;
  for (let i = 0; i < 8; i++) {
    const c = [i & 1 ? hi[0] : lo[0], i & 2 ? hi[1] : lo[1], i & 4 ? hi[2] : lo[2]];
    const d = dot(sub(c, cam.position), fr.f);
    dmin = Math.min(dmin, d); dmax = Math.max(dmax, d);
  }
  const span = Math.max(dmax - dmin, 1e-6);
  let far = dmax + 0.02 * span;
  let near = dmin - 0.02 * span;
  if (fr.ortho) near = Math.max(near, 0); // offline: orthographic rays count hits in front of the image plane
  else near = Math.max(near, far * 1e-4);
  if (far <= near) far = near + span;
  return [near, far];
}

// [px] an upper bound of any filing's screen size: its longest axis at the nearest depth
function largestFootprint(cam, fr, depth) {
  const len = 2 * V.maxAxis;
  if (fr.ortho) return (len / cam.ortho_height) * canvas.height;
  const [lo, hi] = sceneBox();
  let dmin = Infinity;
  for (let i = 0; i < 8; i++) {
    const c = [i & 1 ? hi[0] : lo[0], i & 2 ? hi[1] : lo[1], i & 4 ? hi[2] : lo[2]];
    dmin = Math.min(dmin, dot(sub(c, cam.position), fr.f));
  }
  const d = Math.max(dmin, depth[0]);
  return (len / (2 * d * fr.half[1])) * canvas.height;
}

function setCommonUniforms(prog, cam, fr, depth) {
  const u = prog.u;
  gl.uniform3fv(u.u_eye, cam.position);
  gl.uniform3fv(u.u_right, fr.r);
  gl.uniform3fv(u.u_up, fr.u);
  gl.uniform3fv(u.u_fwd, fr.f);
  gl.uniform2f(u.u_half, fr.half[0], fr.half[1]);
  gl.uniform1i(u.u_ortho, fr.ortho ? 1 : 0);
  gl.uniform2f(u.u_viewport, canvas.width, canvas.height);
  gl.uniform2f(u.u_depth, depth[0], depth[1]);
  const L = V.scene.light;
  if (u.u_lightDir) {
    gl.uniform3fv(u.u_lightDir, L.direction);
    gl.uniform3fv(u.u_lightColor, L.color);
    gl.uniform3fv(u.u_sky, L.sky);
    gl.uniform3fv(u.u_ground, L.ground);
  }
}

const srgbToLinear = (c) => c.map((x) => (x <= 0.04045 ? x / 12.92 : Math.pow((x + 0.055) / 1.055, 2.4)));

// ---- drawing -------------------------------------------------------------------------------
let drawPending = false;
function requestDraw() {
  if (drawPending) return;
  drawPending = true;
  requestAnimationFrame(() => { drawPending = false; draw(); });
}

function draw() {
  if (!V.ready) return;
  const t0 = performance.now();
  const cam = V.camera;
  const fr = cameraFrame(cam);
  const depth = depthRange(cam, fr);
  gl.viewport(0, 0, canvas.width, canvas.height);
  gl.clearColor(0, 0, 0, 1);
  gl.clearDepth(1);
  gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);

  // background
  gl.disable(gl.DEPTH_TEST);
  gl.depthMask(false);
  gl.useProgram(P.background.p);
  setCommonUniforms(P.background, cam, fr, depth);
  gl.uniform3fv(P.background.u.u_background, V.scene.light.background);
  gl.bindVertexArray(emptyVAO);
  gl.drawArrays(gl.TRIANGLES, 0, 3);

  gl.enable(gl.DEPTH_TEST);
  gl.depthFunc(gl.LESS);
  gl.depthMask(true);

  // plate and sources
  if (V.show.scene && V.scene.prims.length) {
    gl.enable(gl.CULL_FACE);
    gl.cullFace(gl.FRONT);
    gl.useProgram(P.prims.p);
    setCommonUniforms(P.prims, cam, fr, depth);
    gl.bindVertexArray(primsVAO);
    const u = P.prims.u;
    for (const pr of V.scene.prims) {
      gl.uniform3fv(u.u_pc, sub(pr.center, cam.position));
      gl.uniform4fv(u.u_pq, pr.quat);
      gl.uniform1i(u.u_kind, pr.kind);
      gl.uniform3fv(u.u_psize, pr.size);
      gl.uniform3fv(u.u_pext, pr.kind === 0 ? pr.size : pr.kind === 1 ? [pr.size[0], pr.size[0], pr.size[2]] : [pr.size[0], pr.size[0], pr.size[0]]);
      gl.uniform3fv(u.u_pole, pr.pole);
      gl.uniform3fv(u.u_pcolor, pr.linear);
      gl.uniform3fv(u.u_pmat, pr.material);
      gl.drawArrays(gl.TRIANGLES, 0, 36);
    }
    gl.disable(gl.CULL_FACE);
  }

  // filings: points for the small ones, quads for the large (filings.vert says why), each one
  // draw of all filings; the quad pass only when the camera is close enough for a large one
  if (V.show.filings && shownHeader && shownHeader.count > 0) {
    const pointMax = Math.min(32, V.pointLimit);
    const split = largestFootprint(cam, fr, depth) > pointMax || V.forceQuads;
    const passes = V.forceQuads ? [P.filings] : split ? [P.filingPoints, P.filings] : [P.filingPoints];
    gl.bindVertexArray(filingsVAO);
    for (const prog of passes) {
      gl.useProgram(prog.p);
      setCommonUniforms(prog, cam, fr, depth);
      const u = prog.u;
      gl.uniform1i(u.u_colorMode, { iron: 0, alignment: 1, inplane: 1, field: 2 }[V.colorMode]);
      const rng = shownHeader.field_range;
      gl.uniform2f(u.u_range, Math.log10(rng[0]), Math.log10(rng[1]));
      gl.uniform3fv(u.u_iron, V.scene.iron.color);
      gl.uniform3fv(u.u_material, V.scene.iron.material);
      gl.uniform3fv(u.u_cmap, V.scene.colormap.flat());
      gl.uniform1i(u.u_split, split && !V.forceQuads ? 1 : 0);
      gl.uniform1f(u.u_pointMax, pointMax);
      gl.uniform1i(u.u_oriented, V.orientedQuads ? 1 : 0);
      if (prog === P.filingPoints) gl.drawArrays(gl.POINTS, 0, shownHeader.count);
      else gl.drawElements(gl.TRIANGLES, 6 * shownHeader.count, gl.UNSIGNED_INT, 0);
    }
    V.lastPasses = passes.length;
  }

  // field lines over the plate
  if (V.show.lines && lineRuns.length) {
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA);
    gl.depthMask(false);
    gl.depthFunc(gl.LEQUAL);
    gl.useProgram(P.lines.p);
    setCommonUniforms(P.lines, cam, fr, depth);
    gl.uniform1f(P.lines.u.u_z, lineZ);
    gl.uniform4f(P.lines.u.u_color, 0.95, 0.35, 0.1, 0.85);
    gl.bindVertexArray(linesVAO);
    for (const [first, count] of lineRuns) gl.drawArrays(gl.LINE_STRIP, first, count);
    gl.disable(gl.BLEND);
    gl.depthMask(true);
  }
  gl.bindVertexArray(null);
  checkGL("draw");
  V.lastDrawMs = performance.now() - t0;
  V.drawCount = (V.drawCount || 0) + 1;
}

// ---- frames --------------------------------------------------------------------------------
function parseFrame(buf) {
  const magic = new TextDecoder().decode(new Uint8Array(buf, 0, 4));
  if (magic !== "WMV1") throw new Error(`frame: unexpected data (magic '${magic}')`);
  const hlen = new DataView(buf).getUint32(4, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, hlen)));
  return header;
}

async function fetchFrame(k) { // k < 0 counts from the end
  if (cache.has(k)) {
    const e = cache.get(k);
    cache.delete(k);
    cache.set(k, e); // most recently used last
    return e;
  }
  const buf = await getBinary(`/api/frame/${k}`);
  const e = { header: parseFrame(buf), buf };
  cache.set(e.header.frame, e);
  V.cacheBytes += buf.byteLength;
  while (V.cacheBytes > CACHE_LIMIT && cache.size > 1) {
    const [oldK, old] = cache.entries().next().value;
    cache.delete(oldK);
    V.cacheBytes -= old.buf.byteLength;
  }
  return e;
}

function upload(e) {
  for (const name of ["position", "orientation", "alignment", "inplane", "field"]) {
    sectionTexture(e, name, T[name === "position" ? "pos" : name === "orientation" ? "quat" : name]);
  }
  shownHeader = e.header;
  quadIndices(shownHeader.count);
  bindFilingTextures();
  checkGL("upload");
}

// the quads' triangles (4 i + (0, 1, 2), 4 i + (2, 1, 3)) for at least n filings
function quadIndices(n) {
  if (V.indexCount >= n) return;
  const idx = new Uint32Array(6 * n);
  for (let i = 0; i < n; i++) {
    const b = 4 * i, o = 6 * i;
    idx[o] = b; idx[o + 1] = b + 1; idx[o + 2] = b + 2; idx[o + 3] = b + 2; idx[o + 4] = b + 1; idx[o + 5] = b + 3;
  }
  gl.bindVertexArray(filingsVAO);
  gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, B.index);
  gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, idx, gl.STATIC_DRAW);
  gl.bindVertexArray(null);
  V.indexCount = n;
}

let showToken = 0;
async function showFrame(k) {
  const token = ++showToken;
  try {
    const e = await fetchFrame(k);
    if (token !== showToken) return; // a later request won
    upload(e);
    V.shownFrame = e.header.frame;
    $("timeline").value = String(e.header.frame);
    updateLabels();
    status(null);
    draw();
  } catch (err) {
    status(String(err.message || err), true);
    throw err;
  }
}

V.setFrame = (k) => showFrame(k).then(() => V.shownFrame);

function fmt(x, d = 1) { return x == null ? "-" : x.toFixed(d); }

function updateLabels() {
  const h = shownHeader;
  if (!h) return;
  $("framelabel").textContent = `frame ${h.frame} / ${V.frames - 1} · step ${h.step.toLocaleString()} · ${(h.time * 1e3).toFixed(3)} ms`;
  const m = h.metric || {};
  const lines = [];
  if (m.median_deg != null) {
    lines.push(`angle to B: median ${fmt(m.median_deg)}°, p90 ${fmt(m.p90_deg)}°`);
    if (m.median_inplane_deg != null) lines.push(`in the plate's plane: ${fmt(m.median_inplane_deg)}° / ${fmt(m.p90_inplane_deg)}°`);
  } else lines.push("no applied field: no alignment metric");
  lines.push(`${h.count.toLocaleString()} filings`);
  $("metric").innerHTML = lines.map((s) => `<div>${s}</div>`).join("");
  updateLegend();
}

function updateLegend() {
  const el = $("legend");
  if (V.colorMode === "iron" || !shownHeader) { el.hidden = true; return; }
  el.hidden = false;
  const bar = $("legend-bar");
  const ctx = bar.getContext("2d");
  const grad = ctx.createLinearGradient(0, 0, bar.width, 0);
  V.scene.colormap.forEach((c, i, all) => grad.addColorStop(i / (all.length - 1), `rgb(${c.map((x) => Math.round(x * 255)).join(",")})`));
  ctx.fillStyle = grad;
  ctx.fillRect(0, 0, bar.width, bar.height);
  if (V.colorMode === "field") {
    const [lo, hi] = shownHeader.field_range;
    $("legend-title").textContent = "|B| of the applied field (log scale)";
    $("legend-lo").textContent = `${(lo * 1e3).toPrecision(3)} mT`;
    $("legend-hi").textContent = `${(hi * 1e3).toPrecision(3)} mT`;
  } else {
    $("legend-title").textContent = V.colorMode === "alignment" ? "|cos| of the angle between long axis and B" : "the same, both projected onto the plate";
    $("legend-lo").textContent = "90° (across)";
    $("legend-hi").textContent = "0° (along)";
  }
}

V.setColor = (mode) => {
  if (!["iron", "alignment", "inplane", "field"].includes(mode)) throw new Error(`colour '${mode}': allowed iron, alignment, inplane, field`);
  V.colorMode = mode;
  $("color").value = mode;
  if (shownHeader) bindFilingTextures();
  updateLegend();
  draw();
};

V.setLayer = (name, on) => {
  V.show[name] = !!on;
  const box = $(`show-${name}`);
  if (box) box.checked = !!on;
  if (name === "lines" && on) loadLines();
  draw();
};

let linesPromise = null;
function loadLines() {
  if (!linesPromise) {
    linesPromise = getJSON("/api/fieldlines").then((fl) => {
      let total = 0;
      for (const l of fl.lines) total += l.length / 2;
      const xy = new Float32Array(total * 2);
      let at = 0;
      lineRuns = [];
      for (const l of fl.lines) { xy.set(l, at * 2); lineRuns.push([at, l.length / 2]); at += l.length / 2; }
      lineZ = fl.z;
      gl.bindVertexArray(linesVAO);
      gl.bindBuffer(gl.ARRAY_BUFFER, B.lines);
      gl.bufferData(gl.ARRAY_BUFFER, xy, gl.STATIC_DRAW);
      gl.enableVertexAttribArray(0);
      gl.vertexAttribPointer(0, 2, gl.FLOAT, false, 0, 0);
      gl.bindVertexArray(null);
      V.fieldLines = fl.lines.length;
      requestDraw();
    }).catch((err) => { linesPromise = null; status(`field lines: ${err.message || err}`, true); });
  }
  return linesPromise;
}
V.loadLines = loadLines;

// ---- snapshot ------------------------------------------------------------------------------
// null while the WebGL context is lost (the image would be blank; the page reloads once it is back)
V.snapshot = () => { if (contextLost()) return null; draw(); return canvas.toDataURL("image/png"); };
function screenshot() {
  const url = V.snapshot();
  if (url === null) { status("no screenshot while the WebGL context is lost; the page reloads once the browser gives it back"); return; }
  const a = document.createElement("a");
  a.href = url;
  a.download = `${V.scene.name || "warpmag"}_frame${String(V.shownFrame).padStart(5, "0")}.png`;
  document.body.appendChild(a);
  a.click();
  a.remove();
}

// ---- interaction ---------------------------------------------------------------------------
function worldPerPixel() {
  const cam = V.camera;
  if (cam.ortho_height != null) return cam.ortho_height / canvas.clientHeight;
  const d = len(sub(cam.target, cam.position));
  return (2 * d * Math.tan((cam.fov_deg * Math.PI) / 360)) / canvas.clientHeight;
}

function orbit(dx, dy) {
  const cam = V.camera;
  const fr = cameraFrame(cam);
  let off = sub(cam.position, cam.target);
  let up = fr.u;
  const yaw = -dx * 0.006, pitch = -dy * 0.006;
  off = rotate(off, [0, 0, 1], yaw); up = rotate(up, [0, 0, 1], yaw);
  const right = rotate(fr.r, [0, 0, 1], yaw);
  off = rotate(off, right, pitch); up = rotate(up, right, pitch);
  cam.position = add(cam.target, off);
  cam.up = up;
  requestDraw();
}

function pan(dx, dy) {
  const cam = V.camera;
  const fr = cameraFrame(cam);
  const s = worldPerPixel();
  const move = add(scale(fr.r, -dx * s), scale(fr.u, dy * s));
  cam.position = add(cam.position, move);
  cam.target = add(cam.target, move);
  requestDraw();
}

function zoom(factor) {
  const cam = V.camera;
  if (cam.ortho_height != null) cam.ortho_height *= factor;
  else cam.position = add(cam.target, scale(sub(cam.position, cam.target), factor));
  requestDraw();
}

function setupInput() {
  const pointers = new Map();
  let last = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("pointerdown", (e) => {
    canvas.setPointerCapture(e.pointerId);
    pointers.set(e.pointerId, { x: e.clientX, y: e.clientY, button: e.button, shift: e.shiftKey });
    last = null;
  });
  const end = (e) => { pointers.delete(e.pointerId); last = null; };
  canvas.addEventListener("pointerup", end);
  canvas.addEventListener("pointercancel", end);
  canvas.addEventListener("pointermove", (e) => {
    const p = pointers.get(e.pointerId);
    if (!p) return;
    if (pointers.size === 1) {
      const dx = e.clientX - p.x, dy = e.clientY - p.y;
      if (p.button === 2 || p.button === 1 || e.shiftKey) pan(dx, dy);
      else orbit(dx, dy);
      p.x = e.clientX; p.y = e.clientY;
    } else if (pointers.size === 2) {
      p.x = e.clientX; p.y = e.clientY;
      const [a, b] = [...pointers.values()];
      const mid = [(a.x + b.x) / 2, (a.y + b.y) / 2];
      const dist = Math.hypot(a.x - b.x, a.y - b.y);
      if (last) {
        pan(mid[0] - last.mid[0], mid[1] - last.mid[1]);
        if (dist > 0 && last.dist > 0) zoom(last.dist / dist);
      }
      last = { mid, dist };
    }
  });
  canvas.addEventListener("wheel", (e) => { e.preventDefault(); zoom(Math.exp(e.deltaY * 0.0015)); }, { passive: false });
  window.addEventListener("keydown", (e) => {
    if (e.target && e.target.tagName === "INPUT" && e.target.type !== "range") return;
    if (e.key === " ") { e.preventDefault(); togglePlay(); }
    else if (e.key === "r") resetView();
    else if (e.key === "ArrowRight") showFrame(Math.min(V.shownFrame + 1, V.frames - 1)).catch(() => {});
    else if (e.key === "ArrowLeft") showFrame(Math.max(V.shownFrame - 1, 0)).catch(() => {});
  });
  $("timeline").addEventListener("input", (e) => { stopPlay(); showFrame(Number(e.target.value)).catch(() => {}); });
  $("play").addEventListener("click", togglePlay);
  $("color").addEventListener("change", (e) => V.setColor(e.target.value));
  $("show-filings").addEventListener("change", (e) => V.setLayer("filings", e.target.checked));
  $("show-scene").addEventListener("change", (e) => V.setLayer("scene", e.target.checked));
  $("show-lines").addEventListener("change", (e) => V.setLayer("lines", e.target.checked));
  $("reset").addEventListener("click", resetView);
  $("shot").addEventListener("click", screenshot);
  window.addEventListener("resize", () => { if (V.fill) { sizeCanvas(); requestDraw(); } });
}

function resetView() { V.camera = JSON.parse(JSON.stringify(V.home)); requestDraw(); }

// ---- playback and a growing run -------------------------------------------------------------
function stopPlay() { V.playing = false; $("play").innerHTML = "&#9654;"; }
function togglePlay() {
  if (V.playing) { stopPlay(); return; }
  V.playing = true;
  $("play").innerHTML = "&#10074;&#10074;";
  const step = async () => {
    if (!V.playing) return;
    const t0 = performance.now();
    const next = (V.shownFrame + 1) % Math.max(V.frames, 1);
    try { await showFrame(next); } catch (e) { stopPlay(); return; }
    if (V.frames > 1) fetchFrame((next + 1) % V.frames).catch(() => {}); // prefetch
    setTimeout(step, Math.max(0, 1000 / V.fps - (performance.now() - t0)));
  };
  step();
}

async function poll() {
  try {
    const info = await getJSON("/api/frames");
    if (info.frames !== V.frames) {
      const atEnd = V.shownFrame === V.frames - 1;
      V.frames = info.frames;
      $("timeline").max = String(Math.max(V.frames - 1, 0));
      if (atEnd && V.follow && !V.playing && V.frames > 0) await showFrame(V.frames - 1);
      else updateLabels();
    }
  } catch (err) {
    status(`polling the run: ${err.message || err}`, true);
  }
  setTimeout(poll, 2000);
}

// ---- start ---------------------------------------------------------------------------------
function numbers(name, n) {
  const v = params.get(name);
  if (v == null) return null;
  const a = v.split(",").map(Number);
  if (a.length !== n || a.some((x) => !Number.isFinite(x))) throw new Error(`URL parameter ${name}=${v}: expected ${n} numbers`);
  return a;
}

function sizeCanvas() {
  const stage = $("stage");
  const dpr = window.devicePixelRatio || 1;
  canvas.width = Math.max(1, Math.round(stage.clientWidth * dpr));
  canvas.height = Math.max(1, Math.round(stage.clientHeight * dpr));
  if (V.camera) { V.camera.width = canvas.width; V.camera.height = canvas.height; }
}

async function start() {
  const t0 = performance.now();
  const w = params.get("width"), h = params.get("height");
  V.fill = !(w && h);
  if (V.fill) { $("stage").classList.add("fill"); sizeCanvas(); }
  else { canvas.width = Number(w); canvas.height = Number(h); }
  const frameWanted = params.has("frame") ? Number(params.get("frame")) : null;
  const mark = (name) => { V.timing[name] = Math.round(performance.now()); };
  V.timing = { start: Math.round(t0) };
  // the scene, the camera, the semi-axes, the shaders and the first frame (the last one unless
  // the URL names one: /api/frame/-1 needs no frame count) travel in parallel
  const sceneP = getJSON("/api/scene");
  const firstP = fetchFrame(frameWanted != null ? frameWanted : -1);
  const eye = numbers("eye", 3), target = numbers("target", 3), up = numbers("up", 3);
  const view = params.get("view") || "top";
  const camP = eye && target ? null : getJSON(`/api/camera?view=${encodeURIComponent(view)}&width=${canvas.width}&height=${canvas.height}`);
  const axesP = getBinary("/api/axes");
  const glP = initGL();
  for (const pr of [firstP, camP, axesP, glP]) if (pr) pr.catch(() => {}); // awaited below; no "unhandled" report meanwhile
  glP.then(() => mark("shaders"), () => {});
  firstP.then(() => mark("frame"), () => {});
  const scene = await sceneP;
  mark("scene");
  V.scene = scene;
  V.frames = scene.frames;
  V.particles = scene.particles;
  if (V.frames === 0) status("the trajectory holds no frames yet; waiting for the run to write one");
  const first = V.frames > 0 ? firstP : null;
  for (const pr of scene.prims) pr.linear = srgbToLinear(pr.color);
  if (eye && target) {
    const fov = params.get("fov"), ortho = params.get("ortho");
    V.camera = { position: eye, target, up: up || [0, 0, 1], fov_deg: ortho ? null : Number(fov || 30), ortho_height: ortho ? Number(ortho) : null, width: canvas.width, height: canvas.height };
  } else V.camera = await camP;
  V.home = JSON.parse(JSON.stringify(V.camera));
  const axes = new Float32Array(await axesP);
  V.maxAxis = axes.reduce((m, x) => Math.max(m, x), 0);
  await glP;
  uploadTexture(T.axes, axes, axes.length / 3, 3, false);
  quadIndices(V.particles);
  $("timeline").max = String(Math.max(V.frames - 1, 0));
  $("color").value = V.colorMode;
  $("show-lines").checked = V.show.lines;
  setupInput();
  V.ready = true;
  if (first) {
    const e = await first;
    upload(e);
    mark("upload");
    V.shownFrame = e.header.frame;
    $("timeline").value = String(e.header.frame);
    updateLabels();
    draw();
    const px = new Uint8Array(4);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px); // waits for the GPU: the frame is on screen
    V.firstFrameMs = performance.now();
    V.startMs = V.firstFrameMs - t0;
  } else draw();
  if (V.show.lines) loadLines();
  setTimeout(poll, 2000);
}

start().catch((err) => {
  if (contextLost()) return; // a compile or upload failed because the context went away: it reloads when restored
  status(String(err.message || err), true);
  console.error(`warpmag viewer: ${err.message || err}`);
});
