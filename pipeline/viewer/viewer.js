/* The run report's 3D viewer: a textured, vertex-coloured or plain triangle mesh, or a
 * coloured point cloud, in WebGL, written by hand so that the report needs no network and no
 * third-party file (pipeline/report.py copies this file into report_files/ of the run folder).
 *
 * Data: window.RECON_MODEL, set by report_files/model.js (a <script src>, not a fetch(): a
 * browser refuses fetch() of file:// URLs):
 *   mode       "texture" | "colour" | "plain" | "points"
 *   positions  base64 little-endian uint16 x y z per vertex, quantised over [box_min, box_max]
 *   uvs        base64 uint16 u v per vertex over [0, 1], image convention (0, 0) the top-left
 *              corner of the texture image (mode "texture")
 *   colors     base64 uint8 r g b per vertex (modes "colour", "points")
 *   indices    base64 uint32, 3 per face (not for "points")
 *   texture    the texture image as a data: URL (a file:// image would taint the canvas)
 *   view       {target, eye, up}: the first view (world coordinates)
 * Controls: drag turns around the target, the wheel zooms, right-drag or shift-drag pans,
 * a double click or the element with data-viewer-reset puts the first view back.
 * window.reconViewer: {ready, error, faces, vertices, reset(), render()} for tests and people.
 */
(function () {
  "use strict";

  function decode(b64, Type) {
    var bin = atob(b64 || "");
    var bytes = new Uint8Array(bin.length);
    for (var i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  }

  // 4 x 4 matrices, column-major as WebGL takes them.
  function perspective(fovy, aspect, near, far) {
    var f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1,
            0, 0, 2 * far * near * nf, 0];
  }
  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function add(a, b) { return [a[0] + b[0], a[1] + b[1], a[2] + b[2]]; }
  function scale(a, s) { return [a[0] * s, a[1] * s, a[2] * s]; }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function cross(a, b) {
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  }
  function norm(a) { var n = Math.sqrt(dot(a, a)) || 1; return [a[0] / n, a[1] / n, a[2] / n]; }
  function lookAt(eye, target, up) {
    var z = norm(sub(eye, target)), x = norm(cross(up, z)), y = cross(z, x);
    return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
            -dot(x, eye), -dot(y, eye), -dot(z, eye), 1];
  }
  function multiply(a, b) {
    var out = new Array(16);
    for (var c = 0; c < 4; c++)
      for (var r = 0; r < 4; r++) {
        var s = 0;
        for (var k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
        out[c * 4 + r] = s;
      }
    return out;
  }

  var VERTEX = [
    "attribute vec3 aPos;",
    "#ifdef UV\nattribute vec2 aUv; varying vec2 vUv;\n#endif",
    "#ifdef COLOR\nattribute vec3 aCol; varying vec3 vCol;\n#endif",
    "#ifdef NORMAL\nattribute vec3 aNrm; varying vec3 vNrm;\n#endif",
    "uniform mat4 uMvp; uniform float uPointSize;",
    "void main() {",
    "  gl_Position = uMvp * vec4(aPos, 1.0);",
    "  gl_PointSize = uPointSize;",
    "#ifdef UV\n  vUv = aUv;\n#endif",
    "#ifdef COLOR\n  vCol = aCol;\n#endif",
    "#ifdef NORMAL\n  vNrm = aNrm;\n#endif",
    "}"
  ].join("\n");
  var FRAGMENT = [
    "precision mediump float;",
    "#ifdef UV\nvarying vec2 vUv; uniform sampler2D uTex;\n#endif",
    "#ifdef COLOR\nvarying vec3 vCol;\n#endif",
    "#ifdef NORMAL\nvarying vec3 vNrm; uniform vec3 uLight;\n#endif",
    "void main() {",
    "#if defined(UV)\n  gl_FragColor = vec4(texture2D(uTex, vUv).rgb, 1.0);",
    "#elif defined(COLOR)\n  gl_FragColor = vec4(vCol, 1.0);",
    "#else\n  float l = 0.3 + 0.7 * abs(dot(normalize(vNrm), uLight));",
    "  gl_FragColor = vec4(vec3(0.78, 0.80, 0.83) * l, 1.0);\n#endif",
    "}"
  ].join("\n");

  function compile(gl, defines) {
    var head = defines.map(function (d) { return "#define " + d + "\n"; }).join("");
    function shader(type, src) {
      var s = gl.createShader(type);
      gl.shaderSource(s, head + src);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      return s;
    }
    var p = gl.createProgram();
    gl.attachShader(p, shader(gl.VERTEX_SHADER, VERTEX));
    gl.attachShader(p, shader(gl.FRAGMENT_SHADER, FRAGMENT));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    return p;
  }

  function vertexNormals(pos, idx) {
    var n = new Float32Array(pos.length);
    for (var f = 0; f < idx.length; f += 3) {
      var a = idx[f] * 3, b = idx[f + 1] * 3, c = idx[f + 2] * 3;
      var u = [pos[b] - pos[a], pos[b + 1] - pos[a + 1], pos[b + 2] - pos[a + 2]];
      var v = [pos[c] - pos[a], pos[c + 1] - pos[a + 1], pos[c + 2] - pos[a + 2]];
      var w = cross(u, v);  // area-weighted
      for (var k = 0; k < 3; k++) { n[a + k] += w[k]; n[b + k] += w[k]; n[c + k] += w[k]; }
    }
    return n;
  }

  function Viewer(canvas, model, status) {
    var self = this;
    this.canvas = canvas;
    this.status = status;
    this.ready = false;
    this.error = null;
    var opts = { preserveDrawingBuffer: true, antialias: true };
    var gl = canvas.getContext("webgl2", opts) || canvas.getContext("webgl", opts);
    if (!gl) throw new Error("this browser has no WebGL: the pictures below show the model");
    this.gl = gl;
    var webgl2 = typeof WebGL2RenderingContext !== "undefined" &&
      gl instanceof WebGL2RenderingContext;

    var q = decode(model.positions, Uint16Array);
    var lo = model.box_min, hi = model.box_max;
    var pos = new Float32Array(q.length);
    for (var i = 0; i < q.length; i++) {
      var k = i % 3;
      pos[i] = lo[k] + (hi[k] - lo[k]) * (q[i] / 65535);
    }
    this.vertices = pos.length / 3;
    this.mode = model.mode;
    var defines = [];
    var buffers = [["aPos", pos, 3, gl.FLOAT, false]];
    if (model.mode === "texture") {
      defines.push("UV");
      buffers.push(["aUv", decode(model.uvs, Uint16Array), 2, gl.UNSIGNED_SHORT, true]);
    } else if (model.mode === "colour" || model.mode === "points") {
      defines.push("COLOR");
      buffers.push(["aCol", decode(model.colors, Uint8Array), 3, gl.UNSIGNED_BYTE, true]);
    }
    var idx = null;
    this.faces = 0;
    if (model.mode !== "points") {
      idx = decode(model.indices, Uint32Array);
      this.faces = idx.length / 3;
      if (model.mode === "plain") {
        defines.push("NORMAL");
        buffers.push(["aNrm", vertexNormals(pos, idx), 3, gl.FLOAT, false]);
      }
    }
    var prog = compile(gl, defines);
    this.prog = prog;
    gl.useProgram(prog);
    buffers.forEach(function (b) {
      var loc = gl.getAttribLocation(prog, b[0]);
      var buf = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, buf);
      gl.bufferData(gl.ARRAY_BUFFER, b[1], gl.STATIC_DRAW);
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, b[2], b[3], b[4], 0, 0);
    });
    if (idx) {
      this.indexType = gl.UNSIGNED_INT;
      if (this.vertices <= 65536) {
        idx = new Uint16Array(idx);
        this.indexType = gl.UNSIGNED_SHORT;
      } else if (!webgl2 && !gl.getExtension("OES_element_index_uint")) {
        throw new Error("this browser's WebGL cannot draw more than 65536 vertices");
      }
      var ib = gl.createBuffer();
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ib);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, idx, gl.STATIC_DRAW);
      this.count = idx.length;
    } else {
      this.count = this.vertices;
    }
    this.uMvp = gl.getUniformLocation(prog, "uMvp");
    this.uLight = gl.getUniformLocation(prog, "uLight");
    gl.uniform1f(gl.getUniformLocation(prog, "uPointSize"),
                 Math.max(1, Math.round(2 * (window.devicePixelRatio || 1))));
    gl.enable(gl.DEPTH_TEST);

    var box = sub(hi, lo);
    this.radius = 0.5 * Math.sqrt(dot(box, box)) || 1;
    this.first = model.view;
    this.reset(false);
    this.bindControls();

    var done = function () { self.ready = true; self.render(); self.say(""); };
    if (model.mode === "texture") {
      var img = new Image();
      img.onload = function () {
        var tex = gl.createTexture();
        gl.bindTexture(gl.TEXTURE_2D, tex);
        gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
        gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGB, gl.RGB, gl.UNSIGNED_BYTE, img);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
        gl.uniform1i(gl.getUniformLocation(prog, "uTex"), 0);
        done();
      };
      img.onerror = function () { self.fail(new Error("the texture image does not decode")); };
      img.src = model.texture;
    } else {
      done();
    }
  }

  Viewer.prototype.say = function (text) {
    if (this.status) {
      this.status.textContent = text;
      this.status.style.display = text ? "" : "none";
    }
  };

  Viewer.prototype.fail = function (err) {
    this.error = String(err && err.message || err);
    this.say(this.error);
  };

  Viewer.prototype.reset = function (draw) {
    var v = this.first;
    this.target = v.target.slice();
    this.up = norm(v.up);
    var d = sub(v.eye, v.target);
    this.distance = Math.sqrt(dot(d, d)) || 2 * this.radius;
    // the orbit's frame: z along up, x towards the first eye (projected), y = z x x
    var z = this.up, e = norm(d);
    var x = sub(e, scale(z, dot(e, z)));
    if (dot(x, x) < 1e-12) x = Math.abs(z[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
    x = norm(sub(x, scale(z, dot(x, z))));
    this.frame = [x, cross(z, x), z];
    this.yaw = 0;
    this.pitch = Math.asin(Math.max(-1, Math.min(1, dot(e, z))));
    if (draw !== false) this.render();
  };

  Viewer.prototype.eye = function () {
    var f = this.frame, cp = Math.cos(this.pitch);
    var dir = add(add(scale(f[0], cp * Math.cos(this.yaw)), scale(f[1], cp * Math.sin(this.yaw))),
                  scale(f[2], Math.sin(this.pitch)));
    return add(this.target, scale(dir, this.distance));
  };

  Viewer.prototype.render = function () {
    var gl = this.gl, c = this.canvas;
    var dpr = window.devicePixelRatio || 1;
    var w = Math.max(1, Math.round(c.clientWidth * dpr)), h = Math.max(1, Math.round(c.clientHeight * dpr));
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
    gl.viewport(0, 0, w, h);
    gl.clearColor(0.13, 0.15, 0.17, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    if (!this.ready) return;
    var eye = this.eye();
    var near = Math.max(this.distance * 0.01, this.radius * 1e-4);
    var far = this.distance + 4 * this.radius;
    var view = lookAt(eye, this.target, this.up);
    gl.useProgram(this.prog);
    gl.uniformMatrix4fv(this.uMvp, false,
                        multiply(perspective(50 * Math.PI / 180, w / h, near, far), view));
    if (this.uLight) gl.uniform3fv(this.uLight, norm(sub(eye, this.target)));
    if (this.mode === "points") gl.drawArrays(gl.POINTS, 0, this.count);
    else gl.drawElements(gl.TRIANGLES, this.count, this.indexType, 0);
  };

  Viewer.prototype.bindControls = function () {
    var self = this, c = this.canvas, last = null, pan = false, frame = 0;
    function redraw() {
      if (!frame) frame = requestAnimationFrame(function () { frame = 0; self.render(); });
    }
    c.addEventListener("contextmenu", function (e) { e.preventDefault(); });
    c.addEventListener("pointerdown", function (e) {
      last = [e.clientX, e.clientY];
      pan = e.button === 2 || e.shiftKey;
      if (c.setPointerCapture) c.setPointerCapture(e.pointerId);
      e.preventDefault();
    });
    c.addEventListener("pointermove", function (e) {
      if (!last) return;
      var dx = e.clientX - last[0], dy = e.clientY - last[1];
      last = [e.clientX, e.clientY];
      if (pan) {
        var eye = self.eye(), fwd = norm(sub(self.target, eye));
        var right = norm(cross(fwd, self.up)), up = cross(right, fwd);
        var s = 2 * self.distance * Math.tan(25 * Math.PI / 180) / (c.clientHeight || 1);
        self.target = add(self.target, add(scale(right, -dx * s), scale(up, dy * s)));
      } else {
        self.yaw -= dx * 0.008;
        self.pitch = Math.max(-1.55, Math.min(1.55, self.pitch + dy * 0.008));
      }
      redraw();
    });
    var end = function () { last = null; };
    c.addEventListener("pointerup", end);
    c.addEventListener("pointercancel", end);
    c.addEventListener("wheel", function (e) {
      e.preventDefault();
      var k = Math.exp((e.deltaMode === 1 ? 33 : 1) * e.deltaY * 0.0015);
      self.distance = Math.max(self.radius * 1e-3, Math.min(self.radius * 50, self.distance * k));
      redraw();
    }, { passive: false });
    c.addEventListener("dblclick", function () { self.reset(); });
    window.addEventListener("resize", redraw);
  };

  function start() {
    var canvas = document.getElementById("viewer-canvas");
    var status = document.getElementById("viewer-status");
    var api = { ready: false, error: null };
    window.reconViewer = api;
    if (!canvas) return;
    var model = window.RECON_MODEL;
    var v;
    try {
      if (!model) throw new Error("no model data (report_files/model.js did not load)");
      v = new Viewer(canvas, model, status);
    } catch (err) {
      api.error = String(err && err.message || err);
      if (status) { status.textContent = api.error; status.style.display = ""; }
      return;
    }
    window.reconViewer = v;
    var resets = document.querySelectorAll("[data-viewer-reset]");
    for (var i = 0; i < resets.length; i++)
      resets[i].addEventListener("click", function () { v.reset(); });
  }

  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start);
  else start();
})();
