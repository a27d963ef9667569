// MaterialGAN viewer: live relighting of the embedded maps (WebGL2), the image model of
// mgan_runtime.render term for term. Written into index.html by mgan_runtime.viewer; no
// network, no libraries. Hook: window.mgan (see docs/viewer.md, "Script hook").
(function () {
  "use strict";
  var DATA = JSON.parse(document.getElementById("mgan-data").textContent);
  var W = DATA.width, H = DATA.height, S = DATA.image_size;
  var state = {cam: null, light: null, ev: 0, mode: "full", normalMap: true, view: null,
               compare: 0.5, zoom: null, tile: 1};
  var TILED = 3;                     // repeats per side of the tiled view
  var gl = null, prog = null, uni = {}, drawn = 0;
  var resolveReady;
  var ready = new Promise(function (r) { resolveReady = r; });
  var el = function (id) { return document.getElementById(id); };
  var canvas = el("live-canvas");

  function message(text) {
    var m = el("live-message");
    m.textContent = text;
    m.hidden = false;
    el("live-stage").classList.add("off");
  }

  // ---- the maps: base64 -> deflate -> uint16 (low bytes, then high bytes) -------------------
  function mapBytes() {
    var b64 = el("mgan-maps").textContent.replace(/\s+/g, "");
    var bin = atob(b64), n = bin.length, u8 = new Uint8Array(n);
    for (var i = 0; i < n; i++) u8[i] = bin.charCodeAt(i);
    if (DATA.maps.compression !== "deflate") return Promise.resolve(u8);
    var ds = new DecompressionStream("deflate");
    var stream = new Blob([u8]).stream().pipeThrough(ds);
    return new Response(stream).arrayBuffer().then(function (buf) { return new Uint8Array(buf); });
  }

  function unshuffle(bytes) {
    var n = bytes.length >> 1, out = new Uint16Array(n);
    for (var i = 0; i < n; i++) out[i] = bytes[i] | (bytes[n + i] << 8);
    return out;
  }

  // ---- WebGL2 -------------------------------------------------------------------------------
  var VS = "#version 300 es\n" +
    "void main() {\n" +
    "  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));\n" +
    "  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);\n" +
    "}\n";
  var FS = document.getElementById("mgan-shader").textContent;

  function compile(type, src) {
    var s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) {
      throw new Error("shader: " + gl.getShaderInfoLog(s));
    }
    return s;
  }

  function setup(values) {
    prog = gl.createProgram();
    gl.attachShader(prog, compile(gl.VERTEX_SHADER, VS));
    gl.attachShader(prog, compile(gl.FRAGMENT_SHADER, FS));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) {
      throw new Error("program: " + gl.getProgramInfoLog(prog));
    }
    gl.useProgram(prog);
    ["uCam", "uLight", "uPower", "uSize", "uImageSize", "uMode", "uNormalMap", "uCollocated",
     "uTile", "uMaps0", "uMaps1", "uMaps2"].forEach(function (k) {
      uni[k] = gl.getUniformLocation(prog, k);
    });
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    var plane = W * H * 3;
    for (var t = 0; t < 3; t++) {
      var tex = gl.createTexture();
      gl.activeTexture(gl.TEXTURE0 + t);
      gl.bindTexture(gl.TEXTURE_2D, tex);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGB16UI, W, H, 0, gl.RGB_INTEGER, gl.UNSIGNED_SHORT,
                    values.subarray(t * plane, (t + 1) * plane));
      gl.uniform1i(uni["uMaps" + t], t);
    }
    gl.bindVertexArray(gl.createVertexArray());
  }

  function resizeCanvas() {          // the canvas: the maps' size, times 3 when tiled
    var t = state.tile;
    if (canvas.width !== W * t || canvas.height !== H * t) {
      canvas.width = W * t;
      canvas.height = H * t;
    }
    if (gl) gl.viewport(0, 0, W * t, H * t);
    layout();
  }

  function draw() {
    if (!gl || !prog) return;
    var p = DATA.light_power, k = Math.pow(2, state.ev);
    gl.uniform3f(uni.uCam, state.cam[0], state.cam[1], state.cam[2]);
    gl.uniform3f(uni.uLight, state.light[0], state.light[1], state.light[2]);
    gl.uniform3f(uni.uPower, p[0] * k, p[1] * k, p[2] * k);
    gl.uniform2f(uni.uSize, W, H);
    gl.uniform1f(uni.uImageSize, S);
    gl.uniform1i(uni.uTile, state.tile);
    gl.uniform1i(uni.uMode, {full: 0, diffuse: 1, specular: 2, normals: 3}[state.mode] || 0);
    gl.uniform1i(uni.uNormalMap, state.normalMap ? 1 : 0);
    var same = state.cam[0] === state.light[0] && state.cam[1] === state.light[1] &&
      state.cam[2] === state.light[2];
    gl.uniform1i(uni.uCollocated, same ? 1 : 0);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    drawn += 1;
  }

  // ---- state and controls -------------------------------------------------------------------
  function fmt(v) { return (Math.round(v * 100) / 100).toFixed(2); }

  function refresh() {
    var v = state.view === null ? null : DATA.views[state.view];
    var d = state.light[2];
    el("ctl-distance").value = String(d);
    el("out-distance").textContent = fmt(d) + " cm";
    el("ctl-exposure").value = String(state.ev);
    el("out-exposure").textContent = (state.ev >= 0 ? "+" : "") + state.ev.toFixed(1) + " EV";
    el("live-readout").textContent = "flash at (" + state.light.map(fmt).join(", ") + ") cm" +
      (state.cam.join() !== state.light.join() ?
        ", camera at (" + state.cam.map(fmt).join(", ") + ") cm" : "") +
      (v ? " \u2014 capture view " + v.name + (v.role === "held out" ? " (held out)" : "") : "");
    var buttons = document.querySelectorAll("[data-view]");
    for (var i = 0; i < buttons.length; i++) {
      buttons[i].classList.toggle("active", Number(buttons[i].dataset.view) === state.view);
    }
    var photo = el("live-photo"), cmp = el("compare-box");
    var showPhoto = v !== null && !!v.photo && state.mode === "full" && state.ev === 0 &&
      state.normalMap && state.tile === 1;
    cmp.hidden = !(v !== null && !!v.photo) || state.tile !== 1;
    if (showPhoto) {
      if (photo.dataset.src !== v.photo) {
        photo.src = el(v.photo).getAttribute("src");
        photo.dataset.src = v.photo;
      }
      photo.hidden = false;
      var pct = 100 * state.compare;
      photo.style.clipPath = "inset(0 " + (100 - pct) + "% 0 0)";
      el("live-split").style.left = pct + "%";
      el("live-split").hidden = pct <= 0 || pct >= 100;
    } else {
      photo.hidden = true;
      el("live-split").hidden = true;
    }
    el("ctl-compare").value = String(Math.round(100 * state.compare));
    el("compare-note").textContent = v === null ? "" : (showPhoto ? "left: photo " + v.name +
      ", right: live render" : "the photo is shown only in the full model at 0 EV");
    var modes = document.getElementsByName("ctl-mode");
    for (var m = 0; m < modes.length; m++) modes[m].checked = modes[m].value === state.mode;
    el("ctl-normalmap").checked = state.normalMap;
    el("ctl-tile").checked = state.tile !== 1;
    resizeCanvas();
    draw();
  }

  function setFlash(x, y, z) {
    z = z === undefined ? state.light[2] : z;
    state.cam = [x, y, z];
    state.light = [x, y, z];
    state.view = null;
    refresh();
  }

  function setView(i) {              // a view name ("03") or an index into the views
    var byName = DATA.views.map(function (v) { return v.name; }).indexOf(String(i));
    i = byName >= 0 ? byName : Number(i);
    if (!(i >= 0 && i < DATA.views.length && Math.floor(i) === i)) {
      throw new Error("no capture view " + i + " (" + DATA.views.length + " views)");
    }
    var v = DATA.views[i];
    state.cam = v.camera.slice();
    state.light = v.light.slice();
    state.view = i;
    refresh();
  }

  function vec3(text) {
    var p = String(text).split(",").map(Number);
    if (p.length !== 3 || p.some(function (x) { return !isFinite(x); })) return null;
    return p;
  }

  // URL parameters (after # or ?): view=N, cam=x,y,z (flash and camera together),
  // light=x,y,z (the light alone), exposure=EV, mode=full|diffuse|specular|normals,
  // normalmap=0|1, compare=0..1, zoom=N (CSS pixels per map pixel), tile=3|1 (the material
  // repeated 3x3 under the flash, so that seams show)
  var MODES = ["full", "diffuse", "specular", "normals"];

  function setOptions(opts) {        // exposure, mode, normal map, compare; bad values ignored
    if ("ev" in opts) {
      var ev = Number(opts.ev);
      if (isFinite(ev)) state.ev = Math.min(8, Math.max(-8, ev));
      else console.warn("mgan viewer: exposure " + opts.ev + " is not a number, ignored");
    }
    if ("mode" in opts) {
      if (MODES.indexOf(String(opts.mode)) >= 0) state.mode = String(opts.mode);
      else console.warn("mgan viewer: mode " + opts.mode + " is not one of " + MODES.join(", "));
    }
    if ("normalMap" in opts) state.normalMap = !!opts.normalMap && opts.normalMap !== "0";
    if ("compare" in opts) {
      var c = Number(opts.compare);
      if (isFinite(c)) state.compare = Math.min(1, Math.max(0, c));
    }
    if ("tile" in opts) {
      var t = Number(opts.tile === true ? TILED : opts.tile === false ? 1 : opts.tile);
      if (t === 1 || t === TILED) state.tile = t;
      else console.warn("mgan viewer: tile " + opts.tile + " is not 1 or " + TILED + ", ignored");
    }
  }

  function applyParams() {
    var text = (location.search.slice(1) + "&" + location.hash.slice(1));
    var q = new URLSearchParams(text);
    if (q.has("zoom")) {
      var z = Number(q.get("zoom"));
      if (z > 0) { state.zoom = z; layout(); }
    }
    var opts = {};
    if (q.has("exposure")) opts.ev = q.get("exposure");
    if (q.has("mode")) opts.mode = q.get("mode");
    if (q.has("normalmap")) opts.normalMap = q.get("normalmap");
    if (q.has("compare")) opts.compare = q.get("compare");
    if (q.has("tile")) opts.tile = q.get("tile");
    setOptions(opts);
    if (q.has("view")) {
      try { setView(q.get("view")); } catch (e) { console.warn("mgan viewer: " + e.message); }
    }
    var c = q.has("cam") ? vec3(q.get("cam")) : null;
    if (c) { state.cam = c; state.light = c.slice(); state.view = null; }
    var l = q.has("light") ? vec3(q.get("light")) : null;
    if (l) { state.light = l; state.view = null; }
    refresh();
  }

  function layout() {                // CSS size: zoom (or fit about 512-720 px) per canvas pixel
    var side = Math.max(W, H) * state.tile;
    var zoom = state.zoom || Math.max(1, Math.floor(512 / side));
    if (!state.zoom && side > 720) zoom = 720 / side;
    el("live-stage").style.width = (W * state.tile * zoom) + "px";
    el("live-stage").style.height = (H * state.tile * zoom) + "px";
  }

  function pointer(e) {
    var r = canvas.getBoundingClientRect();
    var u = (e.clientX - r.left) / r.width, v = (e.clientY - r.top) / r.height;
    u = Math.min(1, Math.max(0, u));
    v = Math.min(1, Math.max(0, v));
    var span = S * state.tile;       // the canvas shows tile x tile repeats, centred
    setFlash((u - 0.5) * span, (0.5 - v) * span, state.light[2]);
  }

  function bind() {
    var dragging = false;
    var stage = el("live-stage");
    stage.addEventListener("pointerdown", function (e) {
      dragging = true;
      stage.setPointerCapture(e.pointerId);
      pointer(e);
      e.preventDefault();
    });
    stage.addEventListener("pointermove", function (e) { if (dragging) pointer(e); });
    stage.addEventListener("pointerup", function () { dragging = false; });
    stage.addEventListener("pointercancel", function () { dragging = false; });
    el("ctl-distance").addEventListener("input", function (e) {
      setFlash(state.light[0], state.light[1], Number(e.target.value));
    });
    el("ctl-exposure").addEventListener("input", function (e) {
      state.ev = Number(e.target.value);
      refresh();
    });
    el("ctl-compare").addEventListener("input", function (e) {
      state.compare = Number(e.target.value) / 100;
      refresh();
    });
    var modes = document.getElementsByName("ctl-mode");
    for (var m = 0; m < modes.length; m++) {
      modes[m].addEventListener("change", function (e) { state.mode = e.target.value; refresh(); });
    }
    el("ctl-normalmap").addEventListener("change", function (e) {
      state.normalMap = e.target.checked;
      refresh();
    });
    el("ctl-tile").addEventListener("change", function (e) {
      state.tile = e.target.checked ? TILED : 1;
      refresh();
    });
    el("ctl-reset").addEventListener("click", function () {
      state.ev = 0; state.mode = "full"; state.normalMap = true; state.tile = 1;
      if (DATA.views.length) setView(0); else setFlash(0, 0, DATA.default_distance);
    });
    var buttons = document.querySelectorAll("[data-view]");
    for (var i = 0; i < buttons.length; i++) {
      buttons[i].addEventListener("click", function (e) {
        setView(e.currentTarget.dataset.view);
        el("live").scrollIntoView({behavior: "smooth"});
      });
    }
    window.addEventListener("hashchange", applyParams);
  }

  function finish(info) {
    document.documentElement.dataset.mganReady = info.webgl2 ? "webgl2" : "static";
    resolveReady(info);
  }

  function start() {
    var d = DATA.default_distance;
    state.cam = [0, 0, d];
    state.light = [0, 0, d];
    if (DATA.views.length) {
      state.cam = DATA.views[0].camera.slice();
      state.light = DATA.views[0].light.slice();
      state.view = 0;
    }
    canvas.width = W;
    canvas.height = H;
    layout();
    try {
      gl = canvas.getContext("webgl2", {preserveDrawingBuffer: true, antialias: false,
                                        alpha: false, depth: false, stencil: false,
                                        premultipliedAlpha: false});
    } catch (e) {
      gl = null;
    }
    bind();
    if (!gl) {
      message("Live relighting needs WebGL2, which this browser does not offer here (it may " +
              "be turned off, or the graphics driver is not supported). Everything below " +
              "(maps, photos, renders, metrics, loss curve, settings) is shown without it.");
      el("live-controls").hidden = true;
      finish({webgl2: false, reason: "no WebGL2 context"});
      return;
    }
    if (typeof DecompressionStream === "undefined") {
      message("Live relighting needs a browser with DecompressionStream (Chrome 80, Firefox " +
              "113, Safari 16.4 or newer). The static part below is complete.");
      el("live-controls").hidden = true;
      finish({webgl2: true, reason: "no DecompressionStream"});
      return;
    }
    mapBytes().then(function (bytes) {
      var values = unshuffle(bytes);
      if (values.length !== W * H * 9) {
        throw new Error("map data: " + values.length + " values, expected " + W * H * 9);
      }
      setup(values);
      applyParams();
      gl.finish();
      finish({webgl2: true, width: W, height: H, draws: drawn,
              renderer: gl.getParameter(gl.RENDERER)});
    }).catch(function (e) {
      console.error("mgan viewer: " + e.message);
      message("The live view failed: " + e.message);
      finish({webgl2: true, reason: String(e.message)});
    });
  }

  window.mgan = {
    ready: ready,
    setView: function (i) { setView(i); if (gl) gl.finish(); },
    setFlash: function (x, y, z) { setFlash(x, y, z); if (gl) gl.finish(); },
    set: function (opts) {
      setOptions(opts || {});
      refresh();
      if (gl) gl.finish();
    },
    state: function () { return JSON.parse(JSON.stringify(state)); },
    views: DATA.views.map(function (v) { return v.name; }),
    pixels: function () { return canvas.toDataURL("image/png"); }
  };
  start();
})();
