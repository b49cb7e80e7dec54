/*
 * triscan report viewer: an interactive WebGL view of a scan's point cloud and mesh.
 *
 * Inlined into the HTML pages written by scanner/report/html.py.  It reads the JSON
 * block #triscan-data (typed arrays as base64, little-endian) and needs nothing else:
 * no libraries, no network.  When WebGL is missing or fails, it says so in #viewer-msg
 * and leaves the rest of the page (preview picture, tables) as it is.
 *
 * Coordinates are the turntable frame: millimetres, z up.
 */
(function () {
  'use strict';

  const msg = document.getElementById('viewer-msg');
  const viewer = document.getElementById('viewer');
  const dataNode = document.getElementById('triscan-data');

  function say(text) {
    if (msg) {
      msg.textContent = text;
      msg.hidden = false;
    }
    if (viewer) viewer.hidden = true;
  }

  // --- data ------------------------------------------------------------------------------

  function decode(blob) {
    const bin = atob(blob.b64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    // A fresh Uint8Array's buffer starts at offset 0, so every typed view is aligned.
    switch (blob.dtype) {
      case 'uint8': return bytes;
      case 'int8': return new Int8Array(bytes.buffer);
      case 'float32': return new Float32Array(bytes.buffer);
      case 'uint32': return new Uint32Array(bytes.buffer);
      default: throw new Error('unknown array type ' + blob.dtype);
    }
  }

  // Viridis-like ramp for "height": perceptually ordered and readable on a dark background.
  const RAMP = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];
  const LASER_COLORS = [[230, 25, 75], [60, 180, 75], [67, 99, 216], [245, 130, 49],
    [145, 30, 180], [66, 212, 244], [240, 50, 230], [191, 239, 69]];
  const GREY = [170, 170, 170];

  function rampColor(t, out, k) {
    t = Math.min(1, Math.max(0, t)) * (RAMP.length - 1);
    const i = Math.min(RAMP.length - 2, Math.floor(t));
    const f = t - i;
    for (let c = 0; c < 3; c++) out[k + c] = RAMP[i][c] + f * (RAMP[i + 1][c] - RAMP[i][c]);
  }

  function heightColors(pos, zlo, zhi) {
    const n = pos.length / 3;
    const out = new Uint8Array(n * 3);
    const span = zhi > zlo ? zhi - zlo : 1;
    for (let i = 0; i < n; i++) rampColor((pos[3 * i + 2] - zlo) / span, out, 3 * i);
    return out;
  }

  function laserColor(l) {
    return l >= 0 ? LASER_COLORS[l % LASER_COLORS.length] : GREY;
  }

  function laserColors(laser) {
    const out = new Uint8Array(laser.length * 3);
    for (let i = 0; i < laser.length; i++) out.set(laserColor(laser[i]), 3 * i);
    return out;
  }

  function greyColors(n) {
    const out = new Uint8Array(n * 3);
    for (let i = 0; i < out.length; i += 3) out.set(GREY, i);
    return out;
  }

  // Area-weighted vertex normals: the cross product's length is twice the triangle's area.
  function vertexNormals(pos, tri) {
    const nrm = new Float32Array(pos.length);
    for (let t = 0; t < tri.length; t += 3) {
      const a = 3 * tri[t], b = 3 * tri[t + 1], c = 3 * tri[t + 2];
      const ux = pos[b] - pos[a], uy = pos[b + 1] - pos[a + 1], uz = pos[b + 2] - pos[a + 2];
      const vx = pos[c] - pos[a], vy = pos[c + 1] - pos[a + 1], vz = pos[c + 2] - pos[a + 2];
      const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      for (const v of [a, b, c]) {
        nrm[v] += nx; nrm[v + 1] += ny; nrm[v + 2] += nz;
      }
    }
    for (let i = 0; i < nrm.length; i += 3) {
      const len = Math.hypot(nrm[i], nrm[i + 1], nrm[i + 2]) || 1;
      nrm[i] /= len; nrm[i + 1] /= len; nrm[i + 2] /= len;
    }
    return nrm;
  }

  // --- 4x4 matrices, column-major as WebGL expects ---------------------------------------

  function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0,
      0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
  }

  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function cross(a, b) {
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function unit(a) {
    const l = Math.hypot(a[0], a[1], a[2]) || 1;
    return [a[0] / l, a[1] / l, a[2] / l];
  }

  function lookAt(eye, target, up) {
    const z = unit(sub(eye, target));
    const x = unit(cross(up, z));
    const y = cross(z, x);
    return new Float32Array([x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
      -dot(x, eye), -dot(y, eye), -dot(z, eye), 1]);
  }

  function multiply(a, b) {
    const out = new Float32Array(16);
    for (let c = 0; c < 4; c++) {
      for (let r = 0; r < 4; r++) {
        let s = 0;
        for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
        out[c * 4 + r] = s;
      }
    }
    return out;
  }

  // --- shaders (GLSL ES 1.00: accepted by WebGL 1 and 2 alike) ----------------------------

  const POINT_VS = [
    'attribute vec3 a_pos;', 'attribute vec3 a_col;',
    'uniform mat4 u_mvp;', 'uniform float u_size;', 'varying vec3 v_col;',
    'void main() {',
    '  gl_Position = u_mvp * vec4(a_pos, 1.0);',
    '  gl_PointSize = u_size;',
    '  v_col = a_col;',
    '}'].join('\n');
  const POINT_FS = [
    'precision mediump float;', 'varying vec3 v_col;',
    'void main() {',
    '  vec2 d = gl_PointCoord - vec2(0.5);',
    '  if (dot(d, d) > 0.25) discard;  // round points when they are large',
    '  gl_FragColor = vec4(v_col, 1.0);',
    '}'].join('\n');
  const MESH_VS = [
    'attribute vec3 a_pos;', 'attribute vec3 a_nrm;', 'attribute vec3 a_col;',
    'uniform mat4 u_mvp;', 'uniform mat4 u_view;',
    'varying vec3 v_nrm;', 'varying vec3 v_col;',
    'void main() {',
    '  gl_Position = u_mvp * vec4(a_pos, 1.0);',
    '  v_nrm = (u_view * vec4(a_nrm, 0.0)).xyz;',
    '  v_col = a_col;',
    '}'].join('\n');
  // Lambert shading with a light fixed to the camera; abs() lights both sides, because a
  // scanned mesh's triangles are not reliably wound one way.
  const MESH_FS = [
    'precision mediump float;', 'varying vec3 v_nrm;', 'varying vec3 v_col;',
    'void main() {',
    '  vec3 l = normalize(vec3(0.3, 0.5, 1.0));',
    '  float lambert = abs(dot(normalize(v_nrm), l));',
    '  gl_FragColor = vec4(v_col * (0.25 + 0.75 * lambert), 1.0);',
    '}'].join('\n');

  function compile(gl, type, src) {
    const sh = gl.createShader(type);
    gl.shaderSource(sh, src);
    gl.compileShader(sh);
    if (!gl.getShaderParameter(sh, gl.COMPILE_STATUS)) {
      throw new Error('shader does not compile: ' + gl.getShaderInfoLog(sh));
    }
    return sh;
  }

  function program(gl, vs, fs) {
    const p = gl.createProgram();
    gl.attachShader(p, compile(gl, gl.VERTEX_SHADER, vs));
    gl.attachShader(p, compile(gl, gl.FRAGMENT_SHADER, fs));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) {
      throw new Error('shaders do not link: ' + gl.getProgramInfoLog(p));
    }
    return p;
  }

  function buffer(gl, target, data) {
    const b = gl.createBuffer();
    gl.bindBuffer(target, b);
    gl.bufferData(target, data, gl.STATIC_DRAW);
    return b;
  }

  // --- the viewer ------------------------------------------------------------------------

  function start() {
    if (!dataNode || !viewer) return;
    const data = JSON.parse(dataNode.textContent);
    const canvas = document.getElementById('viewer-canvas');
    const hasCloud = data.cloud && data.cloud.count > 0;
    const hasMesh = data.mesh && data.mesh.triangle_count > 0;
    if (!hasCloud && !hasMesh) {
      say('This report has no points or triangles to show in 3D.');
      return;
    }
    const opts = { antialias: true, preserveDrawingBuffer: false };
    const gl = canvas.getContext('webgl2', opts) || canvas.getContext('webgl', opts) ||
      canvas.getContext('experimental-webgl', opts);
    if (!gl) {
      say('WebGL is not available in this browser, so the interactive 3D view cannot be ' +
        'shown. The preview picture and the tables in this report still describe the scan.');
      return;
    }
    const isGL2 = typeof WebGL2RenderingContext !== 'undefined' &&
      gl instanceof WebGL2RenderingContext;
    if (msg) msg.hidden = true;

    const pointProg = program(gl, POINT_VS, POINT_FS);
    const meshProg = program(gl, MESH_VS, MESH_FS);
    const [zlo, zhi] = data.z_range;
    const sizeRange = gl.getParameter(gl.ALIASED_POINT_SIZE_RANGE);

    let cloud = null;
    if (hasCloud) {
      const pos = decode(data.cloud.positions);
      const laser = decode(data.cloud.laser);
      const rgb = decode(data.cloud.colors);
      cloud = {
        n: data.cloud.count, pos: buffer(gl, gl.ARRAY_BUFFER, pos),
        // Colour buffers are built on first use: most viewers never leave the first mode.
        colorData: { rgb: rgb, height: () => heightColors(pos, zlo, zhi),
          laser: () => laserColors(laser) },
        colorBuf: {},
      };
    }

    let mesh = null;
    if (hasMesh) {
      const vpos = decode(data.mesh.vertices);
      let tri = decode(data.mesh.triangles);
      const nv = vpos.length / 3;
      let indexType = gl.UNSIGNED_INT;
      if (nv <= 65536) {
        tri = Uint16Array.from(tri);  // needs no extension on WebGL 1
        indexType = gl.UNSIGNED_SHORT;
      } else if (!isGL2 && !gl.getExtension('OES_element_index_uint')) {
        tri = null;
      }
      if (tri) {
        const vcol = data.mesh.colors ? decode(data.mesh.colors) : greyColors(nv);
        mesh = {
          count: tri.length, indexType: indexType,
          pos: buffer(gl, gl.ARRAY_BUFFER, vpos),
          nrm: buffer(gl, gl.ARRAY_BUFFER, vertexNormals(vpos, tri)),
          idx: buffer(gl, gl.ELEMENT_ARRAY_BUFFER, tri),
          colorData: { rgb: vcol, height: () => heightColors(vpos, zlo, zhi) },
          colorBuf: {},
        };
      } else if (!cloud) {
        say('This browser\'s WebGL cannot draw a mesh of more than 65536 vertices.');
        return;
      }
    }

    function colorBuffer(obj, mode) {
      if (!(mode in obj.colorData)) mode = 'rgb';
      if (!obj.colorBuf[mode]) {
        let c = obj.colorData[mode];
        if (typeof c === 'function') c = c();
        obj.colorBuf[mode] = buffer(gl, gl.ARRAY_BUFFER, c);
      }
      return obj.colorBuf[mode];
    }

    // --- controls ---
    const el = (id) => document.getElementById(id);
    const sizeInput = el('viewer-size');
    const modeInput = el('viewer-mode');
    const showPoints = el('viewer-show-points');
    const showMesh = el('viewer-show-mesh');
    const legend = el('viewer-legend');
    if (!data.cloud || !data.cloud.has_color) {
      // A cloud read from a PLY without colours is all black: start with something visible.
      if (!mesh || !data.mesh.colors) modeInput.value = 'height';
    }
    if (!cloud) {
      for (const o of modeInput.options) if (o.value === 'laser') o.disabled = true;
      showPoints.checked = false;
      showPoints.disabled = true;
    }
    if (!mesh) {
      showMesh.checked = false;
      showMesh.disabled = true;
    }

    function showLegend() {
      legend.textContent = '';
      const mode = modeInput.value;
      if (mode === 'height') {
        const bar = document.createElement('span');
        bar.className = 'ramp';
        bar.style.background = 'linear-gradient(to right, ' +
          RAMP.map((c) => 'rgb(' + c.join(',') + ')').join(', ') + ')';
        legend.append(zlo.toFixed(1) + ' mm ', bar, ' ' + zhi.toFixed(1) + ' mm (z)');
      } else if (mode === 'laser') {
        for (const l of data.cloud.lasers) {
          const sw = document.createElement('span');
          sw.className = 'swatch';
          sw.style.background = 'rgb(' + laserColor(l).join(',') + ')';
          legend.append(sw, 'laser ' + l + '  ');
        }
      } else {
        legend.append('colour as captured by the camera');
      }
    }

    // --- camera: orbit about a target, turntable z up ---
    const frame = data.frame;
    const fovy = 45 * Math.PI / 180;
    const cam = {};
    function reset() {
      cam.target = frame.center.slice();
      cam.dist = frame.radius / Math.sin(fovy / 2) * 1.1;
      cam.yaw = -Math.PI / 2;  // looking along +y, the way the camera sees the table
      cam.pitch = 25 * Math.PI / 180;
      redraw();
    }
    function eye() {
      const cp = Math.cos(cam.pitch);
      return [cam.target[0] + cam.dist * cp * Math.cos(cam.yaw),
        cam.target[1] + cam.dist * cp * Math.sin(cam.yaw),
        cam.target[2] + cam.dist * Math.sin(cam.pitch)];
    }

    let pending = false;
    function redraw() {
      if (!pending) {
        pending = true;
        requestAnimationFrame(draw);
      }
    }

    function resize() {
      const dpr = window.devicePixelRatio || 1;
      const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
      const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
      if (canvas.width !== w || canvas.height !== h) {
        canvas.width = w;
        canvas.height = h;
      }
    }

    function attrib(prog, name, buf, size, type, normalized) {
      const loc = gl.getAttribLocation(prog, name);
      if (loc < 0) return;
      gl.bindBuffer(gl.ARRAY_BUFFER, buf);
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, size, type, normalized, 0, 0);
    }

    function resetAttribs() {
      const n = gl.getParameter(gl.MAX_VERTEX_ATTRIBS);
      for (let i = 0; i < n; i++) gl.disableVertexAttribArray(i);
    }

    function draw() {
      pending = false;
      resize();
      gl.viewport(0, 0, canvas.width, canvas.height);
      gl.clearColor(0.11, 0.12, 0.14, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.enable(gl.DEPTH_TEST);
      const e = eye();
      const view = lookAt(e, cam.target, [0, 0, 1]);
      // Near and far planes hug the scene so the depth buffer keeps its precision.
      const near = Math.max(cam.dist - 3 * frame.radius, cam.dist * 0.01);
      const far = cam.dist + 3 * frame.radius;
      const proj = perspective(fovy, canvas.width / canvas.height, near, far);
      const mvp = multiply(proj, view);
      const mode = modeInput.value;

      if (mesh && showMesh.checked) {
        gl.useProgram(meshProg);
        resetAttribs();
        gl.uniformMatrix4fv(gl.getUniformLocation(meshProg, 'u_mvp'), false, mvp);
        gl.uniformMatrix4fv(gl.getUniformLocation(meshProg, 'u_view'), false, view);
        attrib(meshProg, 'a_pos', mesh.pos, 3, gl.FLOAT, false);
        attrib(meshProg, 'a_nrm', mesh.nrm, 3, gl.FLOAT, false);
        attrib(meshProg, 'a_col', colorBuffer(mesh, mode), 3, gl.UNSIGNED_BYTE, true);
        gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, mesh.idx);
        gl.drawElements(gl.TRIANGLES, mesh.count, mesh.indexType, 0);
      }
      if (cloud && showPoints.checked) {
        gl.useProgram(pointProg);
        resetAttribs();
        const px = Number(sizeInput.value) * (window.devicePixelRatio || 1);
        gl.uniformMatrix4fv(gl.getUniformLocation(pointProg, 'u_mvp'), false, mvp);
        gl.uniform1f(gl.getUniformLocation(pointProg, 'u_size'),
          Math.min(sizeRange[1], Math.max(sizeRange[0], px)));
        attrib(pointProg, 'a_pos', cloud.pos, 3, gl.FLOAT, false);
        attrib(pointProg, 'a_col', colorBuffer(cloud, mode), 3, gl.UNSIGNED_BYTE, true);
        gl.drawArrays(gl.POINTS, 0, cloud.n);
      }
    }

    // --- input: drag orbits; right-drag, middle-drag or shift-drag pans; wheel zooms ---
    let drag = null;
    canvas.addEventListener('contextmenu', (ev) => ev.preventDefault());
    canvas.addEventListener('pointerdown', (ev) => {
      drag = { x: ev.clientX, y: ev.clientY, pan: ev.button === 2 || ev.button === 1 ||
        ev.shiftKey };
      try {
        canvas.setPointerCapture(ev.pointerId);  // keep the drag when the pointer leaves
      } catch (err) { /* a synthetic or already released pointer: drag without capture */ }
      ev.preventDefault();
    });
    canvas.addEventListener('pointermove', (ev) => {
      if (!drag) return;
      const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
      drag.x = ev.clientX;
      drag.y = ev.clientY;
      if (drag.pan) {
        // Move the target in the view plane so the scene follows the pointer.
        const fwd = unit(sub(cam.target, eye()));
        const right = unit(cross(fwd, [0, 0, 1]));
        const up = cross(right, fwd);
        const mmPerPx = 2 * cam.dist * Math.tan(fovy / 2) / Math.max(1, canvas.clientHeight);
        for (let i = 0; i < 3; i++) {
          cam.target[i] += (-dx * right[i] + dy * up[i]) * mmPerPx;
        }
      } else {
        cam.yaw -= dx * 0.008;
        const lim = 89 * Math.PI / 180;  // stop short of the pole, where "up" flips
        cam.pitch = Math.min(lim, Math.max(-lim, cam.pitch + dy * 0.008));
      }
      redraw();
    });
    const endDrag = () => { drag = null; };
    canvas.addEventListener('pointerup', endDrag);
    canvas.addEventListener('pointercancel', endDrag);
    canvas.addEventListener('wheel', (ev) => {
      ev.preventDefault();
      const lines = ev.deltaMode === 1 ? 16 : ev.deltaMode === 2 ? 400 : 1;
      cam.dist *= Math.exp(ev.deltaY * lines * 0.0015);
      cam.dist = Math.min(frame.radius * 100, Math.max(frame.radius * 0.01, cam.dist));
      redraw();
    }, { passive: false });
    canvas.addEventListener('dblclick', reset);
    canvas.addEventListener('keydown', (ev) => { if (ev.key === 'r') reset(); });
    el('viewer-reset').addEventListener('click', reset);
    sizeInput.addEventListener('input', redraw);
    modeInput.addEventListener('change', () => { showLegend(); redraw(); });
    showPoints.addEventListener('change', redraw);
    showMesh.addEventListener('change', redraw);
    window.addEventListener('resize', redraw);
    canvas.addEventListener('webglcontextlost', (ev) => {
      ev.preventDefault();
      say('The 3D view lost its WebGL context (the graphics driver was reset); ' +
        'reload the page to see it again.');
    });

    showLegend();
    reset();
  }

  try {
    start();
  } catch (err) {
    say('The 3D view could not start: ' + (err && err.message ? err.message : err));
  }
})();
