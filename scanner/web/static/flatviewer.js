// A plain 2D-canvas stand-in for the three.js view, for browsers without WebGL 2: the same
// methods as PointViewer (append, clear, fit), the points drawn straight into an ImageData
// seen from an angle that a drag turns.  Less pretty, but the scan is still visible.

const TABLE_RADIUS_MM = 100;
const HEIGHT_MM = 200;

export class FlatViewer {
  constructor(container) {
    this.container = container;
    this.canvas = document.createElement('canvas');
    this.canvas.className = 'flat-viewer';
    container.append(this.canvas);
    this.ctx = this.canvas.getContext('2d');
    this.count = 0;
    this.positions = new Float32Array(3 * 65536);
    this.colors = new Uint8Array(3 * 65536);
    this.yaw = -0.35; // radians about z
    this.pitch = 0.5; // radians above the table
    this.userMoved = false;
    this.queued = false;
    this.home();

    let drag = null;
    this.canvas.addEventListener('pointerdown', (ev) => {
      drag = { x: ev.clientX, y: ev.clientY };
      this.canvas.setPointerCapture(ev.pointerId);
    });
    this.canvas.addEventListener('pointermove', (ev) => {
      if (!drag) return;
      this.yaw -= (ev.clientX - drag.x) * 0.01;
      this.pitch = Math.max(-1.5, Math.min(1.5, this.pitch + (ev.clientY - drag.y) * 0.01));
      drag = { x: ev.clientX, y: ev.clientY };
      this.userMoved = true;
      this.requestRender();
    });
    this.canvas.addEventListener('pointerup', () => { drag = null; });
    this.canvas.addEventListener('wheel', (ev) => {
      ev.preventDefault();
      this.scale *= ev.deltaY < 0 ? 1.1 : 1 / 1.1;
      this.userMoved = true;
      this.requestRender();
    }, { passive: false });
    new ResizeObserver(() => this.requestRender()).observe(container);
  }

  append(positions, colors, n) {
    if (3 * (this.count + n) > this.positions.length) {
      let size = this.positions.length;
      while (size < 3 * (this.count + n)) size *= 2;
      const p = new Float32Array(size);
      const c = new Uint8Array(size);
      p.set(this.positions.subarray(0, 3 * this.count));
      c.set(this.colors.subarray(0, 3 * this.count));
      this.positions = p;
      this.colors = c;
    }
    this.positions.set(positions.subarray(0, 3 * n), 3 * this.count);
    this.colors.set(colors.subarray(0, 3 * n), 3 * this.count);
    this.count += n;
    this.requestDataRender();
  }

  clear() {
    this.count = 0;
    this.requestRender();
  }

  home() {
    this.center = [0, 0, HEIGHT_MM / 2];
    this.radius = Math.hypot(TABLE_RADIUS_MM, HEIGHT_MM / 2);
    this.scale = 1;
    this.requestRender();
  }

  fit() {
    if (!this.count) {
      this.home();
      return;
    }
    const lo = [Infinity, Infinity, Infinity];
    const hi = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < 3 * this.count; i += 3) {
      for (let k = 0; k < 3; k++) {
        const v = this.positions[i + k];
        if (v < lo[k]) lo[k] = v;
        if (v > hi[k]) hi[k] = v;
      }
    }
    this.center = lo.map((v, k) => (v + hi[k]) / 2);
    this.radius = Math.max(10, Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2);
    this.scale = 1;
    this.requestRender();
  }

  /** Render for new points at most once a second (cheap for the scanner's CPU during a scan). */
  requestDataRender() {
    if (this.dataTimer) return;
    const wait = Math.max(0, (this.lastDataRender || 0) + 1000 - performance.now());
    this.dataTimer = setTimeout(() => {
      this.dataTimer = null;
      this.lastDataRender = performance.now();
      this.requestRender();
    }, wait);
  }

  requestRender() {
    if (this.queued) return;
    this.queued = true;
    requestAnimationFrame(() => {
      this.queued = false;
      this.render();
    });
  }

  render() {
    const w = this.container.clientWidth;
    const h = this.container.clientHeight;
    if (!w || !h) return;
    if (this.canvas.width !== w || this.canvas.height !== h) {
      this.canvas.width = w;
      this.canvas.height = h;
    }
    const img = this.ctx.createImageData(w, h);
    const px = img.data;
    for (let i = 3; i < px.length; i += 4) {
      px[i - 3] = 244; px[i - 2] = 245; px[i - 1] = 247; px[i] = 255;
    }
    const s = (this.scale * 0.45 * Math.min(w, h)) / this.radius;
    const cy = Math.cos(this.yaw), sy = Math.sin(this.yaw);
    const cp = Math.cos(this.pitch), sp = Math.sin(this.pitch);
    const [ox, oy, oz] = this.center;
    const put = (x, y, z, r, g, b) => {
      // Turn about z, then tilt: screen right = the turned x, screen up = z and depth.
      const dx = x - ox, dy = y - oy, dz = z - oz;
      const u = dx * cy - dy * sy;
      const depth = dx * sy + dy * cy;
      const v = dz * cp - depth * sp;
      const col = Math.round(w / 2 + u * s);
      const row = Math.round(h / 2 - v * s);
      if (col < 0 || row < 0 || col >= w - 1 || row >= h - 1) return;
      for (const o of [0, 4, 4 * w, 4 * w + 4]) { // 2x2 pixels
        const k = 4 * (row * w + col) + o;
        px[k] = r; px[k + 1] = g; px[k + 2] = b;
      }
    };
    for (let a = 0; a < 360; a += 1) { // the table's edge
      const t = (a * Math.PI) / 180;
      put(TABLE_RADIUS_MM * Math.cos(t), TABLE_RADIUS_MM * Math.sin(t), 0, 152, 162, 179);
    }
    const p = this.positions;
    const c = this.colors;
    for (let i = 0; i < 3 * this.count; i += 3) put(p[i], p[i + 1], p[i + 2], c[i], c[i + 1], c[i + 2]);
    this.ctx.putImageData(img, 0, 0);
  }
}
