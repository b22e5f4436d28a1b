/* tessera eRTI viewer: deep zoom over IIIF level-0 tiles, relit per pixel in WebGL 2.
 *
 * Reads erti.json (written by `tessera export --format iiif`) next to this file, or the URL given
 * by ?erti=. The fragment shader computes the thesis's eq. 4.8:
 *
 *   [R,G,B] = { ka La + f_matte(S) [ kd (N.S) + G ks Fs(S, V) ] } [R,G,B]
 *
 * f_matte: the PTM (6 coefficient planes, 8-bit scale/bias), or for the learnt rbf basis (erti.json
 * `rbf`, pipeline.rbf) the RGB f_matte [R,G,B] = rgb * (b_0(S) + sum_k c_k b_k(S)) of 9 planes, the
 * K + 1 basis values b(S) computed here once per light move; N: the normals layer, G: G2 or G3
 * divided by its maximum, La: a uniform ambient luminance (1, as pipeline.render), Fs: Phong [(2N(N.S) - S).V]^alpha or Blinn
 * [N.(S+V)/|S+V|]^alpha, V = (0, 0, 1). Display value = luminance_scale / full_range * result.
 *
 * Pixels without data (outside the mosaic, a calibration sphere no tile covers) have alpha 0 in the
 * PNG tiles and are drawn as a grey checkerboard.
 *
 * Every parameter is in the page's URL (lu, lv, kd, ks, ka, alpha, gloss, model, layer, x, y, z),
 * so a view can be cited. window.tessera exposes the viewer for tests and benchmarks.
 */
'use strict';

(function () {
  const MODES = { erti: 0, ptm: 1, colour: 2, normals: 3, gloss: 4, classes: 5, mean: 6 };
  const NUMERIC = ['lu', 'lv', 'kd', 'ks', 'ka', 'alpha', 'x', 'y', 'z', 'res'];
  const DRAG_SCALE = 0.5;      // resolution factor while the light is dragged (progressive redraw)
  const SMALL_SCREEN = '(max-width: 700px), (max-height: 500px)';   // the panel starts collapsed there

  const VERTEX = `#version 300 es
in vec2 a_pos;
uniform vec4 u_rect;   // clip-space x0, y0, x1, y1
uniform vec4 u_uv;     // texture u0, v0, u1, v1
out vec2 v_uv;
void main() {
  v_uv = mix(u_uv.xy, u_uv.zw, a_pos);
  gl_Position = vec4(mix(u_rect.xy, u_rect.zw, a_pos), 0.0, 1.0);
}`;

  const FRAGMENT = `#version 300 es
precision highp float;
in vec2 v_uv;
out vec4 outColor;
uniform sampler2D u_c0, u_c1, u_colour, u_normals, u_gloss, u_show, u_classes, u_c2;
uniform int u_rbf;            // 1: the learnt rbf basis (9 planes in u_c0..u_c2)
uniform vec3 u_m0;            // rbf: the mean function at S, per channel
uniform mat3 u_B0, u_B1, u_B2;  // rbf: column j = basis value x scale of the plane in channel j
uniform int u_classMask;       // bit i set: class i gets gloss (0: every class does)
uniform vec3 u_palette[10];   // colours of the classes layer, to read a class back
uniform vec3 u_w0, u_w1;      // PTM weight x scale of each coefficient plane (texture channel)
uniform vec3 u_b0, u_b1, u_b2;  // bias of each plane
uniform vec3 u_light;         // S
uniform float u_kd, u_ks, u_ka, u_alpha;
uniform float u_colourMax, u_ambient, u_gain;
uniform int u_mode, u_model, u_glossOn, u_linear;

vec3 srgb(vec3 c) {
  c = clamp(c, 0.0, 1.0);
  return mix(c * 12.92, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}

// no data (alpha 0 in the PNG tiles: outside the mosaic, a calibration sphere no tile covers): a grey
// checkerboard of 8 screen pixels, the usual sign of transparency, never a black or background hole
vec4 nodata() {
  vec2 cell = floor(gl_FragCoord.xy / 8.0);
  return vec4(vec3(mod(cell.x + cell.y, 2.0) < 0.5 ? 0.75 : 0.90), 1.0);
}

void main() {
  if (u_mode >= 2) {               // a stored layer shown as it is
    vec4 t4 = texture(u_show, v_uv);
    if (t4.a < 0.5) { outColor = nodata(); return; }
    vec3 t = t4.rgb;
    if (u_mode == 4 || u_mode == 6) t = vec3(t.r);
    outColor = vec4(t, 1.0);
    return;
  }
  if (texture(u_colour, v_uv).a < 0.5) { outColor = nodata(); return; }
  vec3 c0 = texture(u_c0, v_uv).rgb;
  vec3 c1 = texture(u_c1, v_uv).rgb;
  vec3 rgb = texture(u_colour, v_uv).rgb * u_colourMax;
  vec3 fmc;                                            // f_matte(S) [R, G, B]
  if (u_rbf == 1) {
    vec3 c2 = texture(u_c2, v_uv).rgb;
    fmc = max(u_m0 + u_B0 * (c0 - u_b0) + u_B1 * (c1 - u_b1) + u_B2 * (c2 - u_b2), 0.0) * rgb;
  } else {
    fmc = max(dot(u_w0, c0 - u_b0) + dot(u_w1, c1 - u_b1), 0.0) * rgb;   // f_matte(S), eq. 2.34
  }
  vec3 value;
  if (u_mode == 1) {
    value = fmc;
  } else {
    vec3 N = normalize(texture(u_normals, v_uv).rgb * 2.0 - 1.0);
    vec3 S = u_light;
    const vec3 V = vec3(0.0, 0.0, 1.0);
    float ns = dot(N, S);
    float fs;
    if (u_model == 0) {
      vec3 R = 2.0 * N * ns - S;                       // eq. 2.31
      fs = pow(max(dot(R, V), 0.0), u_alpha);
    } else {
      vec3 H = normalize(S + V);                       // eq. 2.32
      fs = pow(max(dot(N, H), 0.0), u_alpha);
    }
    fs *= step(0.0, ns);                               // no highlight from behind the surface
    float G = u_glossOn == 1 ? texture(u_gloss, v_uv).r : 0.0;
    if (u_classMask != 0) {                            // gloss only on the glossy classes (4.4)
      vec3 c = texture(u_classes, v_uv).rgb;
      int best = 0;
      float dmin = 1e9;
      for (int i = 0; i < 10; i++) {
        vec3 d = c - u_palette[i];
        float dd = dot(d, d);
        if (dd < dmin) { dmin = dd; best = i; }
      }
      if (((u_classMask >> best) & 1) == 0) G = 0.0;
    }
    value = u_ka * u_ambient * rgb + fmc * (u_kd * max(ns, 0.0) + G * u_ks * fs);   // eq. 4.8
  }
  value *= u_gain;
  if (u_linear == 1) value = srgb(value);
  outColor = vec4(clamp(value, 0.0, 1.0), 1.0);
}`;

  function clamp(x, lo, hi) { return Math.min(hi, Math.max(lo, x)); }

  function parseQuery(search) {
    const q = new URLSearchParams(search);
    const out = {};
    for (const [k, v] of q.entries()) {
      if (NUMERIC.includes(k)) { const f = parseFloat(v); if (Number.isFinite(f)) out[k] = f; }
      else out[k] = v;
    }
    return out;
  }

  class Viewer {
    constructor(canvas, options) {
      this.canvas = canvas;
      this.options = options || {};
      const gl = canvas.getContext('webgl2', { preserveDrawingBuffer: true, antialias: false, alpha: false });
      if (!gl) throw new Error('WebGL 2 is not available in this browser');
      this.gl = gl;
      this.cache = new Map();      // key "layer/level/tx/ty" -> {tex, state: 'loading'|'ready'|'error'}
      this.pending = 0;
      this.listeners = [];
      this.dirty = false;
      this.lastRedrawMs = null;
      this.state = {};
      this._program();
    }

    _program() {
      const gl = this.gl;
      const compile = (type, src) => {
        const s = gl.createShader(type);
        gl.shaderSource(s, src);
        gl.compileShader(s);
        if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
        return s;
      };
      const p = gl.createProgram();
      gl.attachShader(p, compile(gl.VERTEX_SHADER, VERTEX));
      gl.attachShader(p, compile(gl.FRAGMENT_SHADER, FRAGMENT));
      gl.linkProgram(p);
      if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
      this.program = p;
      this.loc = {};
      const n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
      for (let i = 0; i < n; i++) {
        const name = gl.getActiveUniform(p, i).name;
        this.loc[name] = gl.getUniformLocation(p, name);
      }
      const buf = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, buf);
      gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([0, 0, 1, 0, 0, 1, 1, 1]), gl.STATIC_DRAW);
      this.vao = gl.createVertexArray();
      gl.bindVertexArray(this.vao);
      const a = gl.getAttribLocation(p, 'a_pos');
      gl.enableVertexAttribArray(a);
      gl.vertexAttribPointer(a, 2, gl.FLOAT, false, 0, 0);
      gl.useProgram(p);
      const units = { u_c0: 0, u_c1: 1, u_colour: 2, u_normals: 3, u_gloss: 4, u_show: 5, u_classes: 6, u_c2: 7 };
      for (const [name, unit] of Object.entries(units)) if (this.loc[name]) gl.uniform1i(this.loc[name], unit);
      this.units = units;
      // a 1x1 black texture stands in for layers a mode does not use
      this.blank = gl.createTexture();
      gl.bindTexture(gl.TEXTURE_2D, this.blank);
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA, 1, 1, 0, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array([0, 0, 0, 255]));
    }

    async load(url) {
      const res = await fetch(url);
      if (!res.ok) throw new Error(`${url}: HTTP ${res.status}; export the result with tessera export --format iiif`);
      const meta = await res.json();
      if (meta.format !== 'tessera-erti/1') throw new Error(`${url}: not a tessera erti.json (format ${meta.format})`);
      this.meta = meta;
      this.base = new URL('.', new URL(url, window.location.href));
      this.W = meta.width; this.H = meta.height;
      this.factors = meta.scale_factors;
      this.tile = meta.tile_size;
      const coef = ['coeff_0'].map((n) => meta.layers[n]);
      this.rbf = meta.rbf && meta.relightable === true && coef[0] ? meta.rbf : null;
      this.relightable = meta.relightable === true && coef[0] && (this.rbf ? true : Array.isArray(meta.monomials) &&
        meta.planes.every((p) => p.layer === 'coeff_0' || p.layer === 'coeff_1'));
      const q = parseQuery(window.location.search);
      const d = meta.defaults || {};
      this.state = {
        lu: 0, lv: 0, kd: 1.25, ks: 0.65, ka: 0, alpha: 75, gloss: 'g2', model: 'phong', layer: 'ptm',
        ...d, ...q,
      };
      if (!this.relightable && ['erti', 'ptm'].includes(this.state.layer)) this.state.layer = 'colour';
      this._clampLight();
      this.resize();
      if (!('z' in q)) this.fit();
      this._ensureTop();
      this.requestDraw();
      return meta;
    }

    on(fn) { this.listeners.push(fn); }
    _emit() { for (const fn of this.listeners) fn(this.state); }

    _clampLight() {
      const s = this.state;
      const r = Math.hypot(s.lu, s.lv);
      if (r > 0.999) { s.lu *= 0.999 / r; s.lv *= 0.999 / r; }
    }

    set(params) {
      Object.assign(this.state, params);
      this._clampLight();
      this.requestDraw();
      this._emit();
    }

    /* Progressive redraw: while the light is dragged the canvas renders at DRAG_SCALE of its
       resolution (a quarter of the pixels, stretched by CSS), and at full resolution on release. */
    setDragging(on) {
      on = Boolean(on);
      if (this.dragging === on) return;
      this.dragging = on;
      const w0 = this.canvas.width;
      this.resize();
      if (this.meta && this.canvas.width !== w0) this.state.z *= this.canvas.width / w0;   // same view
      this.requestDraw();
    }

    resize() {
      // res (URL, 0.25..1): render at a fraction of the device resolution on slow devices
      const drag = this.dragging ? (this.options.dragScale || DRAG_SCALE) : 1;
      const dpr = (window.devicePixelRatio || 1) * clamp(this.state.res || 1, 0.25, 1) * drag;
      const w = Math.max(1, Math.round(this.canvas.clientWidth * dpr));
      const h = Math.max(1, Math.round(this.canvas.clientHeight * dpr));
      if (this.canvas.width !== w || this.canvas.height !== h) {
        this.canvas.width = w; this.canvas.height = h;
      }
      this.requestDraw();
    }

    fit() {
      const cw = this.canvas.width, ch = this.canvas.height;
      const z = Math.min(cw / this.W, ch / this.H);
      Object.assign(this.state, { x: this.W / 2, y: this.H / 2, z });
      this.requestDraw();
      this._emit();
    }

    zoomAt(factor, sx, sy) {   // sx, sy in device pixels of the canvas
      const s = this.state;
      const minZ = 0.5 * Math.min(this.canvas.width / this.W, this.canvas.height / this.H);
      const z = clamp(s.z * factor, minZ, 32);
      const ix = s.x + (sx - this.canvas.width / 2) / s.z;
      const iy = s.y + (sy - this.canvas.height / 2) / s.z;
      s.x = ix - (sx - this.canvas.width / 2) / z;
      s.y = iy - (sy - this.canvas.height / 2) / z;
      s.z = z;
      this.requestDraw();
      this._emit();
    }

    pan(dx, dy) {
      this.state.x -= dx / this.state.z;
      this.state.y -= dy / this.state.z;
      this.requestDraw();
      this._emit();
    }

    /* image pixel -> CSS pixel of the canvas (for tests) */
    imageToCanvas(ix, iy) {
      const s = this.state, dpr = this.canvas.width / this.canvas.clientWidth;
      return [((ix - s.x) * s.z + this.canvas.width / 2) / dpr, ((iy - s.y) * s.z + this.canvas.height / 2) / dpr];
    }

    neededLayers() {
      const s = this.state;
      switch (s.layer) {
        case 'erti': {
          const l = ['coeff_0', 'coeff_1', 'coeff_2', 'colour', 'normals'].filter((n) => this.meta.layers[n]);
          if (s.gloss !== 'none' && this.meta.layers[s.gloss]) {
            l.push(s.gloss);
            if (this.classMask()) l.push('classes');
          }
          return l;
        }
        case 'ptm': return ['coeff_0', 'coeff_1', 'coeff_2', 'colour'].filter((n) => this.meta.layers[n]);
        case 'gloss': return [this.meta.layers[s.gloss] ? s.gloss : (this.meta.layers.g2 ? 'g2' : 'g3')];
        default: return [s.layer];
      }
    }

    /* Bit mask of the classes that get gloss (erti.json gloss_classes), 0 when every class does. */
    classMask() {
      const g = this.meta.gloss_classes;
      if (!Array.isArray(g) || !g.length || !this.meta.layers.classes) return 0;
      return g.reduce((m, c) => (c >= 0 && c < 10 ? m | (1 << c) : m), 0);
    }

    levelFor(z) {
      const ideal = Math.log2(1 / z);
      return clamp(Math.floor(ideal + 1e-6), 0, this.factors.length - 1);
    }

    tileRect(level, tx, ty) {
      const span = this.tile * this.factors[level];
      const x = tx * span, y = ty * span;
      return [x, y, Math.min(span, this.W - x), Math.min(span, this.H - y)];
    }

    tileUrl(layer, level, tx, ty) {
      const s = this.factors[level];
      const [x, y, w, h] = this.tileRect(level, tx, ty);
      const info = this.meta.layers[layer];
      const ws = Math.ceil(w / s), hs = Math.ceil(h / s);
      return new URL(`${info.path}/${x},${y},${w},${h}/${ws},${hs}/0/default.${info.format}`, this.base).href;
    }

    _texture(layer, level, tx, ty) {
      const key = `${layer}/${level}/${tx}/${ty}`;
      let e = this.cache.get(key);
      if (e) return e;
      e = { state: 'loading', tex: null };
      this.cache.set(key, e);
      this.pending++;
      const img = new Image();
      img.crossOrigin = 'anonymous';
      img.decoding = 'async';
      img.onload = () => {
        const gl = this.gl;
        e.tex = gl.createTexture();
        gl.bindTexture(gl.TEXTURE_2D, e.tex);
        gl.pixelStorei(gl.UNPACK_COLORSPACE_CONVERSION_WEBGL, gl.NONE);
        gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, false);
        gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA, gl.RGBA, gl.UNSIGNED_BYTE, img);
        const filter = layer === 'classes' ? gl.NEAREST : gl.LINEAR;
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, filter);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, filter);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
        gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
        e.state = 'ready';
        this.pending--;
        this.requestDraw();
      };
      img.onerror = () => {
        e.state = 'error';
        this.pending--;
        this._error(`could not load ${img.src}`);
        this.requestDraw();
      };
      img.src = this.tileUrl(layer, level, tx, ty);
      return e;
    }

    _tileReady(layers, level, tx, ty, load) {
      let ok = true;
      for (const l of layers) {
        const key = `${l}/${level}/${tx}/${ty}`;
        const e = load ? this._texture(l, level, tx, ty) : this.cache.get(key);
        if (e && load) e.used = this.frame;   // wanted in this view: never evicted while loading the rest
        if (!e || e.state !== 'ready') ok = false;
      }
      return ok;
    }

    _ensureTop() {
      const top = this.factors.length - 1;
      this._tileReady(this.neededLayers(), top, 0, 0, true);
    }

    visibleTiles(level) {
      const s = this.state, span = this.tile * this.factors[level];
      const hw = this.canvas.width / 2 / s.z, hh = this.canvas.height / 2 / s.z;
      const x0 = Math.max(0, s.x - hw), x1 = Math.min(this.W, s.x + hw);
      const y0 = Math.max(0, s.y - hh), y1 = Math.min(this.H, s.y + hh);
      const out = [];
      if (x1 <= x0 || y1 <= y0) return out;
      for (let ty = Math.floor(y0 / span); ty * span < y1; ty++)
        for (let tx = Math.floor(x0 / span); tx * span < x1; tx++) out.push([tx, ty]);
      return out;
    }

    requestDraw() {
      if (this.dirty || !this.meta) return;
      this.dirty = true;
      requestAnimationFrame(() => { this.dirty = false; this.draw(); });
    }

    _uniforms() {
      const gl = this.gl, s = this.state, m = this.meta, L = this.loc;
      gl.uniform1i(L.u_mode, MODES[s.layer] ?? 0);
      if (s.layer === 'erti' || s.layer === 'ptm') {
        const lw = Math.sqrt(Math.max(0, 1 - s.lu * s.lu - s.lv * s.lv));
        gl.uniform1i(L.u_rbf, this.rbf ? 1 : 0);
        if (this.rbf) this._rbfUniforms([s.lu, s.lv, lw]);
        // each coefficient plane is a monomial lu^a lv^b lw^c of the basis (PTM, Drew et al.)
        const weightOfPlane = this.rbf ? null : m.monomials.map(([a, b, c]) => (s.lu ** a) * (s.lv ** b) * (lw ** c));
        const w = [[0, 0, 0], [0, 0, 0]], b = [[0, 0, 0], [0, 0, 0], [0, 0, 0]];
        for (const p of m.planes) {
          const t = { coeff_0: 0, coeff_1: 1, coeff_2: 2 }[p.layer] ?? -1;
          if (t < 0) continue;
          if (!this.rbf && t < 2) w[t][p.channel] = weightOfPlane[p.index] * p.scale;
          b[t][p.channel] = p.bias;
        }
        gl.uniform3fv(L.u_w0, w[0]); gl.uniform3fv(L.u_w1, w[1]);
        gl.uniform3fv(L.u_b0, b[0]); gl.uniform3fv(L.u_b1, b[1]);
        if (L.u_b2) gl.uniform3fv(L.u_b2, b[2]);
        gl.uniform3f(L.u_light, s.lu, s.lv, lw);
        gl.uniform1f(L.u_kd, s.kd); gl.uniform1f(L.u_ks, s.ks); gl.uniform1f(L.u_ka, s.ka);
        gl.uniform1f(L.u_alpha, Math.max(1, s.alpha));
        gl.uniform1i(L.u_model, s.model === 'blinn' ? 1 : 0);
        gl.uniform1i(L.u_glossOn, s.gloss !== 'none' && m.layers[s.gloss] ? 1 : 0);
        gl.uniform1i(L.u_classMask, this.classMask());
        if (m.layers.classes && L['u_palette[0]']) {
          const pal = new Float32Array(30);
          m.layers.classes.palette.forEach((c, i) => { if (i < 10) pal.set(c.map((x) => x / 255), 3 * i); });
          for (let i = m.layers.classes.palette.length; i < 10; i++) pal.set([-10, -10, -10], 3 * i);
          gl.uniform3fv(L['u_palette[0]'], pal);
        }
        gl.uniform1f(L.u_colourMax, m.layers.colour ? m.layers.colour.max : 1);
        gl.uniform1f(L.u_ambient, (m.rendering && m.rendering.ambient != null) ? m.rendering.ambient : 1.0);
        const gain = (m.luminance_scale || m.full_range) / (m.full_range || 255);
        gl.uniform1f(L.u_gain, gain);
        gl.uniform1i(L.u_linear, m.encoding === 'linear' ? 1 : 0);
      }
    }

    /* The rbf basis at light S (erti.json rbf: features [exp(-|S - l_i|^2 / (2 sigma^2)), 1, lu, lv]
       times the table (N + 3, K + 1, C)), folded with each plane's scale into the shader's uniforms. */
    _rbfUniforms(S) {
      const gl = this.gl, L = this.loc, r = this.rbf, K = r.planes, C = r.channels, n = r.lights.length / 3;
      const f = new Float64Array(n + 3);
      for (let i = 0; i < n; i++) {
        const dx = S[0] - r.lights[3 * i], dy = S[1] - r.lights[3 * i + 1], dz = S[2] - r.lights[3 * i + 2];
        f[i] = Math.exp(-(dx * dx + dy * dy + dz * dz) / (2 * r.sigma * r.sigma));
      }
      f[n] = 1; f[n + 1] = S[0]; f[n + 2] = S[1];
      const base = new Float64Array((K + 1) * C);   // base[k * C + c]
      for (let j = 0; j < n + 3; j++) {
        if (f[j] === 0) continue;
        const row = j * (K + 1) * C;
        for (let q = 0; q < (K + 1) * C; q++) base[q] += f[j] * r.table[row + q];
      }
      const at = (k, c) => base[k * C + (C === 1 ? 0 : c)];
      gl.uniform3f(L.u_m0, at(0, 0), at(0, 1), at(0, 2));
      const B = [new Float32Array(9), new Float32Array(9), new Float32Array(9)];
      for (const p of this.meta.planes) {
        const t = { coeff_0: 0, coeff_1: 1, coeff_2: 2 }[p.layer] ?? -1;
        if (t < 0 || p.index >= K) continue;
        for (let c = 0; c < 3; c++) B[t][3 * p.channel + c] = at(p.index + 1, c) * p.scale;   // column = channel
      }
      gl.uniformMatrix3fv(L.u_B0, false, B[0]);
      gl.uniformMatrix3fv(L.u_B1, false, B[1]);
      gl.uniformMatrix3fv(L.u_B2, false, B[2]);
    }

    _bind(layers, level, tx, ty) {
      const gl = this.gl, s = this.state;
      const slot = (name) => {
        if (['erti', 'ptm'].includes(s.layer)) {
          if (name === 'coeff_0') return this.units.u_c0;
          if (name === 'coeff_1') return this.units.u_c1;
          if (name === 'coeff_2') return this.units.u_c2;
          if (name === 'colour') return this.units.u_colour;
          if (name === 'normals') return this.units.u_normals;
          if (name === 'classes') return this.units.u_classes;
          return this.units.u_gloss;
        }
        return this.units.u_show;
      };
      for (let u = 0; u <= 7; u++) { gl.activeTexture(gl.TEXTURE0 + u); gl.bindTexture(gl.TEXTURE_2D, this.blank); }
      for (const name of layers) {
        const e = this.cache.get(`${name}/${level}/${tx}/${ty}`);
        if (e) e.used = this.frame;
        gl.activeTexture(gl.TEXTURE0 + slot(name));
        gl.bindTexture(gl.TEXTURE_2D, e && e.tex ? e.tex : this.blank);
      }
    }

    /* Draw every visible tile of the wanted level; a tile not loaded yet is drawn from its nearest
       loaded ancestor (a coarser level), so each screen pixel is drawn once. */
    draw() {
      if (!this.meta) return;
      const gl = this.gl, s = this.state;
      const t0 = performance.now();
      this.frame = (this.frame || 0) + 1;
      gl.viewport(0, 0, this.canvas.width, this.canvas.height);
      gl.clearColor(0.07, 0.07, 0.07, 1);
      gl.clear(gl.COLOR_BUFFER_BIT);
      gl.useProgram(this.program);
      gl.bindVertexArray(this.vao);
      this._uniforms();
      const layers = this.neededLayers();
      const level = this.levelFor(s.z);
      this._ensureTop();
      const cw = this.canvas.width, ch = this.canvas.height;
      const toClip = (x, y) => [((x - s.x) * s.z + cw / 2) / cw * 2 - 1, 1 - ((y - s.y) * s.z + ch / 2) / ch * 2];
      let missing = 0;
      for (const [tx, ty] of this.visibleTiles(level)) {
        const rect = this.tileRect(level, tx, ty);
        let lv = level, ax = tx, ay = ty;
        if (!this._tileReady(layers, level, tx, ty, true)) {
          missing++;
          lv = -1;
          for (let up = level + 1; up < this.factors.length; up++) {
            const f = this.factors[up] / this.factors[level];
            const px = Math.floor(tx / f), py = Math.floor(ty / f);
            if (this._tileReady(layers, up, px, py, false)) { lv = up; ax = px; ay = py; break; }
          }
          if (lv < 0) continue;
        }
        const arect = this.tileRect(lv, ax, ay);
        const [x0, y0] = toClip(rect[0], rect[1]);
        const [x1, y1] = toClip(rect[0] + rect[2], rect[1] + rect[3]);
        gl.uniform4f(this.loc.u_rect, x0, y0, x1, y1);
        gl.uniform4f(this.loc.u_uv, (rect[0] - arect[0]) / arect[2], (rect[1] - arect[1]) / arect[3],
          (rect[0] + rect[2] - arect[0]) / arect[2], (rect[1] + rect[3] - arect[1]) / arect[3]);
        this._bind(layers, lv, ax, ay);
        gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
      }
      this.complete = missing === 0 && this.pending === 0;
      this._evict();
      this.lastDrawCpuMs = performance.now() - t0;
      this.drawCount = (this.drawCount || 0) + 1;
      this._emitDrawn();
    }

    _emitDrawn() { if (this.onDrawn) this.onDrawn(); }

    /* Keep GPU memory bounded: drop the least recently drawn textures beyond MAX_TEXTURES (never the
       top level, never one drawn in this frame, never one still loading). */
    _evict() {
      const max = this.options.maxTextures || 1200;
      if (this.cache.size <= max) return;
      const top = String(this.factors.length - 1);
      const old = [...this.cache.entries()]
        .filter(([k, e]) => e.state !== 'loading' && (e.used || 0) < this.frame && k.split('/')[1] !== top)
        .sort((a, b) => (a[1].used || 0) - (b[1].used || 0));
      for (const [k, e] of old.slice(0, this.cache.size - max)) {
        if (e.tex) this.gl.deleteTexture(e.tex);
        this.cache.delete(k);
      }
    }

    /* Draw now and wait for the GPU: the redraw time a light move costs. */
    redrawTimed() {
      const gl = this.gl, px = new Uint8Array(4);
      const t0 = performance.now();
      this.draw();
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);   // waits for the frame to finish
      this.lastRedrawMs = performance.now() - t0;
      return this.lastRedrawMs;
    }

    /* Resolves once every visible tile of the current mode is loaded and drawn. */
    ready(timeoutMs) {
      const limit = performance.now() + (timeoutMs || 20000);
      return new Promise((resolve, reject) => {
        const check = () => {
          if (this.errors && this.errors.length) { reject(new Error(this.errors.join('; '))); return; }
          if (this.meta) {
            this.draw();
            if (this.complete) { resolve(true); return; }
          }
          if (performance.now() > limit) { reject(new Error('tiles did not load in time')); return; }
          setTimeout(check, 30);
        };
        check();
      });
    }

    _error(msg) {
      (this.errors = this.errors || []).push(msg);
      if (this.options.onError) this.options.onError(msg);
    }

    query() {
      const s = this.state, q = new URLSearchParams(window.location.search);
      const r = (v, n) => String(Math.round(v * 10 ** n) / 10 ** n);
      for (const k of ['lu', 'lv']) q.set(k, r(s[k], 3));
      for (const k of ['kd', 'ks', 'ka']) q.set(k, r(s[k], 2));
      q.set('alpha', r(s.alpha, 0));
      for (const k of ['gloss', 'model', 'layer']) q.set(k, s[k]);
      q.set('x', r(s.x, 1)); q.set('y', r(s.y, 1)); q.set('z', r(s.z, 4));
      if (s.res && s.res !== 1) q.set('res', r(s.res, 2));
      return q.toString();
    }
  }

  /* ---------------------------------------------------------------- user interface */

  function drawPad(pad, s) {
    const c = pad.getContext('2d'), w = pad.width, r = w / 2 - 4;
    c.clearRect(0, 0, w, w);
    c.fillStyle = '#222'; c.strokeStyle = '#777';
    c.beginPath(); c.arc(w / 2, w / 2, r, 0, 2 * Math.PI); c.fill(); c.stroke();
    c.strokeStyle = '#444';
    c.beginPath(); c.arc(w / 2, w / 2, r / 2, 0, 2 * Math.PI); c.stroke();
    c.beginPath(); c.moveTo(4, w / 2); c.lineTo(w - 4, w / 2); c.moveTo(w / 2, 4); c.lineTo(w / 2, w - 4); c.stroke();
    const x = w / 2 + s.lu * r, y = w / 2 - s.lv * r;
    const g = c.createRadialGradient(x, y, 1, x, y, 9);
    g.addColorStop(0, '#fff8c0'); g.addColorStop(1, 'rgba(255, 220, 80, 0)');
    c.fillStyle = g; c.beginPath(); c.arc(x, y, 9, 0, 2 * Math.PI); c.fill();
    c.fillStyle = '#ffe070'; c.beginPath(); c.arc(x, y, 3.5, 0, 2 * Math.PI); c.fill();
  }

  function lightFrom(el, ev, radiusFraction) {
    const b = el.getBoundingClientRect();
    const r = Math.min(b.width, b.height) / 2 * (radiusFraction || 1);
    let lu = (ev.clientX - b.left - b.width / 2) / r, lv = -(ev.clientY - b.top - b.height / 2) / r;
    const n = Math.hypot(lu, lv);
    if (n > 1) { lu /= n; lv /= n; }
    return { lu, lv };
  }

  /* The classes layer's legend: each class's palette colour and its mean-value (MV) range from the
     thresholds (§4.4), the glossy classes marked; shown while the classes layer is. */
  function drawLegend(box, viewer) {
    const m = viewer.meta, cls = m.layers.classes;
    const show = viewer.state.layer === 'classes' && cls && Array.isArray(cls.palette);
    box.hidden = !show;
    if (!show || box.dataset.built) return;
    const t = Array.isArray(cls.thresholds) ? cls.thresholds : (m.thresholds || []);
    const glossy = Array.isArray(m.gloss_classes) ? m.gloss_classes : [];
    const n = Math.max(cls.palette.length, t.length + 1);
    const f = (x) => Number(x).toFixed(2);
    const rows = [];
    for (let i = 0; i < n && i < cls.palette.length; i++) {
      const range = t.length === 0 ? '' : (i === 0 ? `MV < ${f(t[0])}` : (i >= t.length ? `MV \u2265 ${f(t[t.length - 1])}`
        : `${f(t[i - 1])} \u2264 MV < ${f(t[i])}`));
      const [r, g, b] = cls.palette[i];
      rows.push(`<div class="entry"><span class="swatch" style="background: rgb(${r}, ${g}, ${b})"></span>` +
        `class ${i}${range ? ': ' + range : ''}${glossy.includes(i) ? ' (gloss)' : ''}</div>`);
    }
    box.innerHTML = `<div class="title">classes (mean-value cuts)</div>${rows.join('')}`;
    box.dataset.built = '1';
  }

  /* A scale bar of a round length (1, 2 or 5 x 10^k mm) when the export knows its pixel size. */
  function drawScaleBar(box, viewer) {
    const mm = viewer.meta.pixel_size_mm;
    if (!(mm > 0)) { box.hidden = true; return; }
    const dpr = viewer.canvas.width / viewer.canvas.clientWidth;
    const cssPerMm = viewer.state.z / dpr / mm;            // CSS pixels per millimetre on screen
    const want = 120 / cssPerMm;                            // about 120 CSS pixels
    const p = 10 ** Math.floor(Math.log10(want));
    const len = [1, 2, 5, 10].map((k) => k * p).filter((v) => v <= want).pop() || p;
    const label = len >= 1000 ? `${len / 1000} m` : (len >= 10 ? `${len / 10} cm` : `${len} mm`);
    box.hidden = false;
    box.querySelector('.bar').style.width = `${(len * cssPerMm).toFixed(1)}px`;
    box.querySelector('.label').textContent = label;
    box.dataset.mm = String(len);
  }

  function setupUI(viewer) {
    const $ = (id) => document.getElementById(id);
    const canvas = viewer.canvas, pad = $('lightpad'), status = $('status');
    const sliders = ['kd', 'ks', 'ka', 'alpha'];
    const selects = ['layer', 'gloss', 'model'];
    const refresh = (s) => {
      for (const k of sliders) {
        if ($(k) && document.activeElement !== $(k)) $(k).value = s[k];
        if ($(`${k}-out`)) $(`${k}-out`).textContent = k === 'alpha' ? Math.round(s[k]) : Number(s[k]).toFixed(2);
      }
      for (const k of selects) if ($(k)) $(k).value = s[k];
      drawPad(pad, s);
    };
    for (const k of sliders) $(k).addEventListener('input', (e) => viewer.set({ [k]: parseFloat(e.target.value) }));
    for (const k of selects) $(k).addEventListener('change', (e) => viewer.set({ [k]: e.target.value }));
    if (!viewer.relightable) for (const o of $('layer').options) if (['erti', 'ptm'].includes(o.value)) o.disabled = true;
    for (const o of $('gloss').options) if (o.value !== 'none' && !viewer.meta.layers[o.value]) o.disabled = true;

    let urlTimer = null;
    viewer.on((s) => {
      refresh(s);
      clearTimeout(urlTimer);
      urlTimer = setTimeout(() => history.replaceState(null, '', `${location.pathname}?${viewer.query()}`), 150);
    });
    viewer.onDrawn = () => {
      const tiles = viewer.pending ? ` | loading ${viewer.pending} tiles` : '';
      const ms = viewer.lastRedrawMs != null ? ` | redraw ${viewer.lastRedrawMs.toFixed(1)} ms` : '';
      status.textContent = `${viewer.W}\u00d7${viewer.H} | zoom ${viewer.state.z.toFixed(2)}${ms}${tiles}`;
      drawLegend($('legend'), viewer);
      drawScaleBar($('scalebar'), viewer);
    };
    refresh(viewer.state);

    // the circular control
    let padDrag = false;
    pad.addEventListener('pointerdown', (e) => { padDrag = true; pad.setPointerCapture(e.pointerId); viewer.setDragging(true); viewer.set(lightFrom(pad, e, (pad.width / 2 - 4) / (pad.width / 2))); });
    pad.addEventListener('pointermove', (e) => { if (padDrag) viewer.set(lightFrom(pad, e, (pad.width / 2 - 4) / (pad.width / 2))); });
    const padUp = () => { padDrag = false; viewer.setDragging(false); };
    pad.addEventListener('pointerup', padUp);
    pad.addEventListener('pointercancel', padUp);

    // dragging on the image: light (default) or pan; shift / right / middle button pans; wheel zooms
    const pointers = new Map();
    let pinch = null;
    const dpr = () => canvas.width / canvas.clientWidth;
    canvas.addEventListener('contextmenu', (e) => e.preventDefault());
    canvas.addEventListener('pointerdown', (e) => {
      canvas.setPointerCapture(e.pointerId);
      pointers.set(e.pointerId, { x: e.clientX, y: e.clientY, pan: $('drag').value === 'pan' || e.shiftKey || e.button !== 0 });
      if (pointers.size === 2) {
        const [a, b] = [...pointers.values()];
        pinch = { d: Math.hypot(a.x - b.x, a.y - b.y), x: (a.x + b.x) / 2, y: (a.y + b.y) / 2 };
      } else if (!pointers.get(e.pointerId).pan) { viewer.setDragging(true); viewer.set(lightFrom(canvas, e)); }
    });
    canvas.addEventListener('pointermove', (e) => {
      const p = pointers.get(e.pointerId);
      if (!p) return;
      if (pointers.size === 2 && pinch) {
        p.x = e.clientX; p.y = e.clientY;
        const [a, b] = [...pointers.values()];
        const d = Math.hypot(a.x - b.x, a.y - b.y), cx = (a.x + b.x) / 2, cy = (a.y + b.y) / 2;
        const rect = canvas.getBoundingClientRect();
        viewer.pan((cx - pinch.x) * dpr(), (cy - pinch.y) * dpr());
        if (pinch.d > 0) viewer.zoomAt(d / pinch.d, (cx - rect.left) * dpr(), (cy - rect.top) * dpr());
        pinch = { d, x: cx, y: cy };
        return;
      }
      if (p.pan) viewer.pan((e.clientX - p.x) * dpr(), (e.clientY - p.y) * dpr());
      else viewer.set(lightFrom(canvas, e));
      p.x = e.clientX; p.y = e.clientY;
    });
    const up = (e) => {
      pointers.delete(e.pointerId);
      if (pointers.size < 2) pinch = null;
      if (pointers.size === 0) viewer.setDragging(false);   // full resolution on release
    };
    canvas.addEventListener('pointerup', up);
    canvas.addEventListener('pointercancel', up);
    canvas.addEventListener('wheel', (e) => {
      e.preventDefault();
      const rect = canvas.getBoundingClientRect();
      viewer.zoomAt(Math.exp(-e.deltaY * 0.0015), (e.clientX - rect.left) * dpr(), (e.clientY - rect.top) * dpr());
    }, { passive: false });
    $('drag').addEventListener('change', (e) => canvas.classList.toggle('pan', e.target.value === 'pan'));
    $('zoom-in').addEventListener('click', () => viewer.zoomAt(1.5, canvas.width / 2, canvas.height / 2));
    $('zoom-out').addEventListener('click', () => viewer.zoomAt(1 / 1.5, canvas.width / 2, canvas.height / 2));
    $('fit').addEventListener('click', () => viewer.fit());
    $('link').addEventListener('click', () => {
      const url = `${location.origin}${location.pathname}?${viewer.query()}`;
      history.replaceState(null, '', url);
      if (navigator.clipboard) navigator.clipboard.writeText(url).catch(() => {});
    });
    $('toggle').addEventListener('click', () => $('panel').classList.toggle('hidden'));
    window.addEventListener('resize', () => viewer.resize());

    // device tilt (phones): the light follows the tilt relative to the pose when it was switched on
    let rest = null;
    const onTilt = (e) => {
      if (e.beta == null || e.gamma == null) return;
      if (!rest) rest = { beta: e.beta, gamma: e.gamma };
      const rad = Math.PI / 180;
      let lu = Math.sin(clamp(e.gamma - rest.gamma, -80, 80) * rad);
      let lv = Math.sin(clamp(e.beta - rest.beta, -80, 80) * rad);
      const n = Math.hypot(lu, lv);
      if (n > 1) { lu /= n; lv /= n; }
      viewer.set({ lu, lv });
    };
    $('tilt').addEventListener('change', async (e) => {
      if (e.target.checked) {
        rest = null;
        const D = window.DeviceOrientationEvent;
        if (D && typeof D.requestPermission === 'function') {
          try { if ((await D.requestPermission()) !== 'granted') { e.target.checked = false; return; } }
          catch (err) { e.target.checked = false; return; }
        }
        window.addEventListener('deviceorientation', onTilt);
        viewer.tiltActive = true;
      } else {
        window.removeEventListener('deviceorientation', onTilt);
        viewer.tiltActive = false;
      }
    });
  }

  /* ?erti= may name metadata of this site only: another origin's file would steer what the page shows. */
  function sameOrigin(src) {
    const url = new URL(src, window.location.href);
    if (url.origin !== window.location.origin) throw new Error(`?erti=${src}: only a file of this site (${window.location.origin}) can be opened`);
    return url.href;
  }

  async function main() {
    const canvas = document.getElementById('view');
    const errorBox = document.getElementById('error');
    const showError = (msg) => { errorBox.textContent = msg; };
    let viewer;
    try {
      viewer = new Viewer(canvas, { onError: showError });
      window.tessera = viewer;
      const q = new URLSearchParams(window.location.search);
      await viewer.load(sameOrigin(q.get('erti') || 'erti.json'));
      setupUI(viewer);
      if (q.get('panel') === '0') document.getElementById('panel').style.display = 'none';
      // a phone: the image first, the controls one tap away (the toggle)
      else if (!q.has('panel') && window.matchMedia(SMALL_SCREEN).matches) document.getElementById('panel').classList.add('hidden');
      viewer.loaded = true;
    } catch (err) {
      showError(String(err && err.message ? err.message : err));
      window.tesseraError = String(err);
      throw err;
    }
  }

  window.TesseraViewer = Viewer;
  if (document.readyState === 'loading') document.addEventListener('DOMContentLoaded', main);
  else main();
})();
