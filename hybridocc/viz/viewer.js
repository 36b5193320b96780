// hybridocc voxel viewer: plain WebGL1, no external resources. The page embeds its data as JSON in
// <script id="viewer-data">; see hybridocc/viz/viewer.py for the layout. After the first frame it sets
// window.__viewerReady = true, window.__voxelCount (voxels drawn) and the text of <pre id="status">.
(function () {
  "use strict";
  var statusEl = document.getElementById("status");
  function fail(msg) {
    statusEl.textContent = "error: " + msg;
    statusEl.className = "err";
    window.__viewerError = String(msg);
  }
  window.onerror = function (msg, src, line) { fail(msg + " (line " + line + ")"); };

  var D = JSON.parse(document.getElementById("viewer-data").textContent);
  var FACE_CORNERS = [  // per face (-x, +x, -y, +y, -z, +z): 4 corners of the unit cube
    [[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]], [[1, 0, 0], [1, 1, 0], [1, 1, 1], [1, 0, 1]],
    [[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]], [[0, 1, 0], [1, 1, 0], [1, 1, 1], [0, 1, 1]],
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]];
  var FACE_NORMALS = [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]];
  var CORNER_UV = [[0, 0], [255, 0], [255, 255], [0, 255]];
  var TRI = [0, 1, 2, 0, 2, 3];
  var LIGHT = normalize([0.35, 0.55, 0.76]);

  // ------------------------------------------------------------------------------- small maths
  function normalize(v) { var n = Math.hypot(v[0], v[1], v[2]) || 1; return [v[0] / n, v[1] / n, v[2] / n]; }
  function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function perspective(fovy, aspect, near, far) {  // column-major
    var f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0];
  }
  function lookAt(eye, target, up) {
    var z = normalize(sub(eye, target)), x = normalize(cross(up, z)), y = cross(z, x);
    return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
            -dot(x, eye), -dot(y, eye), -dot(z, eye), 1];
  }
  function mul(a, b) {  // a * b, column-major
    var o = new Array(16);
    for (var c = 0; c < 4; c++) for (var r = 0; r < 4; r++) {
      var s = 0;
      for (var k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      o[c * 4 + r] = s;
    }
    return o;
  }

  // ------------------------------------------------------------------------------- data decode
  function decode(vol) {
    var bin = atob(vol.data), n = vol.n, bytes = new Uint8Array(bin.length);
    for (var i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    var cb = vol.coordBytes, need = n * (3 * cb + 2);
    if (bytes.length !== need) throw new Error("volume " + vol.name + ": " + bytes.length + " bytes, expected " + need);
    var C = cb === 2 ? Uint16Array : Uint8Array;
    var buf = bytes.buffer;
    return { x: new C(buf, 0, n), y: new C(buf, n * cb, n), z: new C(buf, 2 * n * cb, n),
             label: new Uint8Array(buf, 3 * n * cb, n), faces: new Uint8Array(buf, 3 * n * cb + n, n) };
  }

  var SHADE = FACE_NORMALS.map(function (nrm) { return 0.42 + 0.58 * Math.max(0, dot(nrm, LIGHT)); });
  function shaded(label, f) {
    var rgb = D.colors[label], s = SHADE[f];
    return [Math.min(255, rgb[0] * s), Math.min(255, rgb[1] * s), Math.min(255, rgb[2] * s)];
  }

  // Instanced path (ANGLE_instanced_arrays): one instance per exposed face, grouped by face direction,
  // 12 bytes each: uint16 x, y, z, pad (voxel index) | uint8 r, g, b, 255 (colour shaded for that face).
  function buildInstances(vol) {
    var v = decode(vol), n = vol.n, count = [0, 0, 0, 0, 0, 0], i, f;
    for (i = 0; i < n; i++) for (f = 0; f < 6; f++) if (v.faces[i] & (1 << f)) count[f]++;
    var start = [0], total = 0;
    for (f = 0; f < 6; f++) { start[f] = total; total += count[f]; }
    var buf = new ArrayBuffer(Math.max(1, total) * 12), u16 = new Uint16Array(buf), u8 = new Uint8Array(buf);
    var k = start.slice();
    for (i = 0; i < n; i++) {
      for (f = 0; f < 6; f++) {
        if (!(v.faces[i] & (1 << f))) continue;
        var j = k[f]++, c = shaded(v.label[i], f);
        u16[j * 6] = v.x[i]; u16[j * 6 + 1] = v.y[i]; u16[j * 6 + 2] = v.z[i];
        u8[j * 12 + 8] = c[0]; u8[j * 12 + 9] = c[1]; u8[j * 12 + 10] = c[2]; u8[j * 12 + 11] = 255;
      }
    }
    return { data: buf, count: count, start: start, voxels: n };
  }

  // Batched fallback: 6 vertices per exposed face, 20 bytes each: uint16 voxel x, y, z, pad |
  // uint8 r, g, b, 255 | uint8 corner x, y, z, 0 | uint8 u, v (0 or 255), 0, 0.
  function buildMesh(vol) {
    var v = decode(vol), n = vol.n, nf = 0, i, f;
    for (i = 0; i < n; i++) for (f = 0; f < 6; f++) if (v.faces[i] & (1 << f)) nf++;
    var buf = new ArrayBuffer(Math.max(1, nf) * 6 * 20), u16 = new Uint16Array(buf), u8 = new Uint8Array(buf);
    var k = 0;
    for (i = 0; i < n; i++) {
      for (f = 0; f < 6; f++) {
        if (!(v.faces[i] & (1 << f))) continue;
        var c = shaded(v.label[i], f);
        for (var t = 0; t < 6; t++) {
          var cn = FACE_CORNERS[f][TRI[t]], uv = CORNER_UV[TRI[t]], o = k * 20;
          u16[k * 10] = v.x[i]; u16[k * 10 + 1] = v.y[i]; u16[k * 10 + 2] = v.z[i];
          u8[o + 8] = c[0]; u8[o + 9] = c[1]; u8[o + 10] = c[2]; u8[o + 11] = 255;
          u8[o + 12] = cn[0]; u8[o + 13] = cn[1]; u8[o + 14] = cn[2];
          u8[o + 16] = uv[0]; u8[o + 17] = uv[1];
          k++;
        }
      }
    }
    return { data: buf, vertices: nf * 6, voxels: n };
  }

  // ------------------------------------------------------------------------------------ WebGL
  var canvas = document.getElementById("gl");
  var gl = canvas.getContext("webgl", { preserveDrawingBuffer: true, antialias: true }) ||
           canvas.getContext("experimental-webgl", { preserveDrawingBuffer: true });
  if (!gl) { fail("WebGL is not available in this browser"); return; }
  var inst = /[?&#]batched\b/.test(window.location.href) ? null : gl.getExtension("ANGLE_instanced_arrays");

  // Position = origin + (voxel + corner) * size + offset. Edges (darkened face borders) fade out where a
  // voxel spans few pixels, to avoid moire far away.
  var VS = "attribute vec3 a_corner; attribute vec2 a_uv; attribute vec3 a_voxel; attribute vec3 a_col;" +
    "uniform mat4 u_mvp; uniform vec3 u_origin; uniform vec3 u_size; uniform vec3 u_offset;" +
    "uniform float u_edge; uniform float u_pxPerUnit;" +
    "varying vec3 v_col; varying vec2 v_uv; varying float v_edge;" +
    "void main() { vec3 p = u_origin + (a_voxel + a_corner) * u_size + u_offset; gl_Position = u_mvp * vec4(p, 1.0);" +
    "  v_col = a_col; v_uv = a_uv; v_edge = u_edge * smoothstep(5.0, 14.0, u_pxPerUnit / max(gl_Position.w, 1e-3)); }";
  var FS = "precision mediump float; varying vec3 v_col; varying vec2 v_uv; varying float v_edge;" +
    "void main() { vec2 e = min(v_uv, 1.0 - v_uv); float d = min(e.x, e.y);" +
    "  float k = mix(0.55, 1.0, smoothstep(0.02, 0.10, d)); gl_FragColor = vec4(v_col * mix(1.0, k, v_edge), 1.0); }";
  function shader(type, src) {
    var s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error("shader: " + gl.getShaderInfoLog(s));
    return s;
  }
  var prog = gl.createProgram();
  gl.attachShader(prog, shader(gl.VERTEX_SHADER, VS));
  gl.attachShader(prog, shader(gl.FRAGMENT_SHADER, FS));
  var A = { corner: 0, uv: 1, voxel: 2, col: 3 };  // attribute 0 is never instanced
  Object.keys(A).forEach(function (k) { gl.bindAttribLocation(prog, A[k], "a_" + k); });
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error("link: " + gl.getProgramInfoLog(prog));
  gl.useProgram(prog);
  var U = {};
  ["u_mvp", "u_origin", "u_size", "u_offset", "u_edge", "u_pxPerUnit"].forEach(function (n) { U[n] = gl.getUniformLocation(prog, n); });
  [A.corner, A.uv, A.voxel, A.col].forEach(function (l) { gl.enableVertexAttribArray(l); });
  gl.enable(gl.DEPTH_TEST);
  gl.clearColor(0.114, 0.125, 0.149, 1);

  // Face templates for the instanced path: per face direction 6 vertices of (corner xyz, uv) floats.
  var tmpl = new Float32Array(6 * 6 * 5);
  for (var tf = 0; tf < 6; tf++) for (var tt = 0; tt < 6; tt++) {
    var tc = FACE_CORNERS[tf][TRI[tt]], tuv = CORNER_UV[TRI[tt]];
    tmpl.set([tc[0], tc[1], tc[2], tuv[0] / 255, tuv[1] / 255], (tf * 6 + tt) * 5);
  }
  var tmplBuf = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, tmplBuf);
  gl.bufferData(gl.ARRAY_BUFFER, tmpl, gl.STATIC_DRAW);

  var meshes = D.volumes.map(function () { return null; });
  function mesh(i) {
    if (!meshes[i]) {
      var m = inst ? buildInstances(D.volumes[i]) : buildMesh(D.volumes[i]);
      m.buffer = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, m.buffer);
      gl.bufferData(gl.ARRAY_BUFFER, m.data, gl.STATIC_DRAW);
      m.data = null;
      meshes[i] = m;
    }
    return meshes[i];
  }
  function drawMesh(m) {
    if (inst) {
      for (var f = 0; f < 6; f++) {
        if (!m.count[f]) continue;
        gl.bindBuffer(gl.ARRAY_BUFFER, tmplBuf);
        gl.vertexAttribPointer(A.corner, 3, gl.FLOAT, false, 20, f * 6 * 20);
        gl.vertexAttribPointer(A.uv, 2, gl.FLOAT, false, 20, f * 6 * 20 + 12);
        gl.bindBuffer(gl.ARRAY_BUFFER, m.buffer);
        gl.vertexAttribPointer(A.voxel, 3, gl.UNSIGNED_SHORT, false, 12, m.start[f] * 12);
        gl.vertexAttribPointer(A.col, 3, gl.UNSIGNED_BYTE, true, 12, m.start[f] * 12 + 8);
        inst.vertexAttribDivisorANGLE(A.voxel, 1);
        inst.vertexAttribDivisorANGLE(A.col, 1);
        inst.drawArraysInstancedANGLE(gl.TRIANGLES, 0, 6, m.count[f]);
      }
      inst.vertexAttribDivisorANGLE(A.voxel, 0);
      inst.vertexAttribDivisorANGLE(A.col, 0);
    } else if (m.vertices > 0) {
      gl.bindBuffer(gl.ARRAY_BUFFER, m.buffer);
      gl.vertexAttribPointer(A.voxel, 3, gl.UNSIGNED_SHORT, false, 20, 0);
      gl.vertexAttribPointer(A.col, 3, gl.UNSIGNED_BYTE, true, 20, 8);
      gl.vertexAttribPointer(A.corner, 3, gl.UNSIGNED_BYTE, false, 20, 12);
      gl.vertexAttribPointer(A.uv, 2, gl.UNSIGNED_BYTE, true, 20, 16);
      gl.drawArrays(gl.TRIANGLES, 0, m.vertices);
    }
  }

  // Ego marker: a flat arrow at the frame origin pointing forward, 11 floats per vertex
  // (corner xyz in metres, uv, voxel = 0, colour).
  var fwd = D.forward === "x" ? [1, 0] : [0, 1], side = [fwd[1], -fwd[0]];
  function xy(a, b) { return [a * fwd[0] + b * side[0], a * fwd[1] + b * side[1]]; }
  var ego = [xy(2.0, 0), xy(-1.0, 1.1), xy(-1.0, -1.1)];
  var egoData = new Float32Array(3 * 11);
  ego.forEach(function (p, j) { egoData.set([p[0], p[1], 0.05, 0.5, 0.5, 0, 0, 0, 1, 1, 1], j * 11); });
  var egoBuf = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, egoBuf);
  gl.bufferData(gl.ARRAY_BUFFER, egoData, gl.STATIC_DRAW);
  function drawEgo() {
    gl.bindBuffer(gl.ARRAY_BUFFER, egoBuf);
    gl.vertexAttribPointer(A.corner, 3, gl.FLOAT, false, 44, 0);
    gl.vertexAttribPointer(A.uv, 2, gl.FLOAT, false, 44, 12);
    gl.vertexAttribPointer(A.voxel, 3, gl.FLOAT, false, 44, 20);
    gl.vertexAttribPointer(A.col, 3, gl.FLOAT, false, 44, 32);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
  }
  var lo = D.origin, ext = [0, 1, 2].map(function (a) { return D.shape[a] * D.voxelSize[a]; });
  var egoInside = lo[0] <= 0 && 0 <= lo[0] + ext[0] && lo[1] <= 0 && 0 <= lo[1] + ext[1];

  // ------------------------------------------------------------------------------- view state
  var views = D.volumes.map(function (v, i) { return { label: v.name, shown: [i] }; });
  if (D.volumes.length > 1) views.push({ label: "Side by side", shown: D.volumes.map(function (_, i) { return i; }) });
  var state = { view: 0, edges: 1 };
  var gap = 0.08 * Math.max(ext[0], ext[1]);
  function offsetOf(slot, count) {  // side by side along the vehicle's right
    var step = (D.forward === "x" ? ext[1] : ext[0]) + gap, s = (slot - (count - 1) / 2) * step;
    return D.forward === "x" ? [0, -s, 0] : [s, 0, 0];
  }
  var cam = {};
  function resetCamera() {
    var count = views[state.view].shown.length;
    cam.target = [lo[0] + ext[0] / 2, lo[1] + ext[1] / 2, lo[2] + ext[2] * 0.2];
    cam.az = D.forward === "x" ? Math.PI : -Math.PI / 2;  // behind the vehicle, looking forward
    cam.el = 0.85;
    var span = Math.max(ext[0], ext[1]) * (1 + (count - 1) * 0.55);
    cam.dist = 1.25 * span;
  }

  function draw() {
    var dpr = window.devicePixelRatio || 1;
    var w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    gl.viewport(0, 0, w, h);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    var ce = Math.cos(cam.el), eye = [cam.target[0] + cam.dist * ce * Math.cos(cam.az),
      cam.target[1] + cam.dist * ce * Math.sin(cam.az), cam.target[2] + cam.dist * Math.sin(cam.el)];
    var fovy = 0.8, mvp = mul(perspective(fovy, w / h, cam.dist * 0.01, cam.dist * 10), lookAt(eye, cam.target, [0, 0, 1]));
    var minSize = Math.min(D.voxelSize[0], D.voxelSize[1], D.voxelSize[2]);
    gl.uniform1f(U.u_pxPerUnit, (h / 2) / Math.tan(fovy / 2) * minSize);
    gl.uniformMatrix4fv(U.u_mvp, false, new Float32Array(mvp));
    gl.uniform1f(U.u_edge, state.edges);
    var shown = views[state.view].shown, drawn = 0;
    shown.forEach(function (vi, slot) {
      var m = mesh(vi), off = offsetOf(slot, shown.length);
      gl.uniform3fv(U.u_origin, D.origin);
      gl.uniform3fv(U.u_size, D.voxelSize);
      gl.uniform3fv(U.u_offset, off);
      drawMesh(m);
      drawn += m.voxels;
      if (egoInside) {
        gl.uniform3fv(U.u_origin, [0, 0, lo[2] + ext[2] * 0.5]);
        gl.uniform3fv(U.u_size, [1, 1, 1]);
        drawEgo();
      }
    });
    return drawn;
  }
  var pending = false;
  function requestDraw() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(function () { pending = false; draw(); });
  }

  // -------------------------------------------------------------------------------------- UI
  document.getElementById("title").textContent = D.title || "hybridocc occupancy";
  var viewsEl = document.getElementById("views");
  var buttons = views.map(function (v, i) {
    var b = document.createElement("button");
    b.textContent = v.label;
    b.title = "key " + (i + 1);
    b.onclick = function () { setView(i); };
    viewsEl.appendChild(b);
    return b;
  });
  function fmt(n) { return n.toLocaleString("en-US"); }
  function updatePanel() {
    buttons.forEach(function (b, i) { b.className = i === state.view ? "on" : ""; });
    var shown = views[state.view].shown, counts = {}, occ = 0, kept = 0;
    shown.forEach(function (vi) {
      var v = D.volumes[vi];
      occ += v.occupied; kept += v.n;
      Object.keys(v.classCounts).forEach(function (c) { counts[c] = (counts[c] || 0) + v.classCounts[c]; });
    });
    var names = shown.map(function (vi) { return D.volumes[vi].name; }).join(" | ");
    document.getElementById("info").textContent = names + ": " + fmt(occ) + " occupied voxels, " + fmt(kept) +
      " drawn (hidden interior culled)";
    var legend = document.getElementById("legend");
    legend.innerHTML = "";
    Object.keys(counts).map(Number).sort(function (a, b) { return a - b; }).forEach(function (c) {
      var li = document.createElement("li"), sw = document.createElement("span"), nm = document.createElement("span"),
          ct = document.createElement("span");
      sw.className = "sw";
      sw.style.background = "rgb(" + D.colors[c].join(",") + ")";
      nm.textContent = c + " " + D.classes[c];
      ct.className = "n";
      ct.textContent = fmt(counts[c]);
      li.appendChild(sw); li.appendChild(nm); li.appendChild(ct);
      legend.appendChild(li);
    });
  }
  function setView(i) {
    var resize = views[i].shown.length !== views[state.view].shown.length;
    state.view = i;
    if (resize) resetCamera();
    updatePanel();
    requestDraw();
  }

  var drag = null;
  canvas.addEventListener("contextmenu", function (e) { e.preventDefault(); });
  canvas.addEventListener("mousedown", function (e) {
    drag = { x: e.clientX, y: e.clientY, pan: e.button === 2 || e.shiftKey };
    e.preventDefault();
  });
  window.addEventListener("mouseup", function () { drag = null; });
  window.addEventListener("mousemove", function (e) {
    if (!drag) return;
    var dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      var k = cam.dist * 0.0015, ca = Math.cos(cam.az), sa = Math.sin(cam.az);
      // screen right = (-sin az, cos az, 0) seen from the eye; screen up (ground plane) = (-cos az, -sin az)
      cam.target[0] += k * (dx * sa + dy * -ca);
      cam.target[1] += k * (-dx * ca + dy * -sa);
    } else {
      cam.az -= dx * 0.008;
      cam.el = Math.max(-1.5, Math.min(1.55, cam.el + dy * 0.008));
    }
    requestDraw();
  });
  canvas.addEventListener("wheel", function (e) {
    e.preventDefault();
    cam.dist = Math.max(1, Math.min(5000, cam.dist * Math.exp(e.deltaY * 0.0012)));
    requestDraw();
  }, { passive: false });
  canvas.addEventListener("dblclick", function () { resetCamera(); requestDraw(); });
  window.addEventListener("keydown", function (e) {
    var n = parseInt(e.key, 10);
    if (n >= 1 && n <= views.length) setView(n - 1);
    if (e.key === "e") { state.edges = 1 - state.edges; requestDraw(); }
    if (e.key === "h") { var p = document.getElementById("panel"); p.style.display = p.style.display === "none" ? "" : "none"; }
  });
  window.addEventListener("resize", requestDraw);

  // ------------------------------------------------------------------------------- first frame
  var hashView = /view=(\d+)/.exec(window.location.hash || "");  // e.g. viewer.html#view=3 (1-based)
  if (hashView && +hashView[1] >= 1 && +hashView[1] <= views.length) state.view = +hashView[1] - 1;
  resetCamera();
  updatePanel();
  var count = draw();
  var glErr = gl.getError();
  if (glErr !== gl.NO_ERROR) { fail("WebGL error " + glErr); return; }
  window.__voxelCount = count;
  window.__viewerReady = true;
  window.__viewerMode = statusEl.dataset.mode = inst ? "instanced" : "batched";
  statusEl.textContent = "ok " + count + " voxels";
})();
