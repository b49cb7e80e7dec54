// The scan's point cloud in three.js: one THREE.Points over a preallocated buffer that
// the point chunks are appended to.  It renders only when something changed (points,
// the orbit controls, the size), so an idle page costs no CPU.
//
// Units are millimetres in the turntable frame, z up: the table is about 100 mm in
// radius and objects are up to about 200 mm tall.

import * as THREE from 'three';
import { OrbitControls } from './vendor/three/OrbitControls.js';

/** Least milliseconds between renders caused by arriving points. */
const DATA_RENDER_MS = 1000;

const INITIAL_CAPACITY = 250000;
const TABLE_RADIUS_MM = 100;
const HEIGHT_MM = 200;

// sRGB byte -> linear float: three.js treats vertex colours as linear and converts the
// output to sRGB, so the scan's colours come out as captured.
const SRGB_TO_LINEAR = new Float32Array(256);
for (let i = 0; i < 256; i++) {
  const c = i / 255;
  SRGB_TO_LINEAR[i] = c <= 0.04045 ? c / 12.92 : ((c + 0.055) / 1.055) ** 2.4;
}

export class PointViewer {
  /** Build the view inside `container` (throws when WebGL is not available). */
  constructor(container) {
    this.container = container;
    this.count = 0;
    this.capacity = INITIAL_CAPACITY;
    this.min = new THREE.Vector3(Infinity, Infinity, Infinity);
    this.max = new THREE.Vector3(-Infinity, -Infinity, -Infinity);
    this.userMoved = false;
    this.frameQueued = false;

    // No antialiasing: points gain little from it, and software WebGL pays dearly for it.
    this.renderer = new THREE.WebGLRenderer({ antialias: false });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.setClearColor(0xf4f5f7, 1);
    container.append(this.renderer.domElement);

    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(40, 1, 1, 5000);
    this.camera.up.set(0, 0, 1);

    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.enableDamping = false; // damping needs a render loop; we render on demand
    this.controls.addEventListener('change', () => this.requestRender());
    this.controls.addEventListener('start', () => { this.userMoved = true; });

    this.addTable();
    this.allocate(this.capacity);
    this.home();

    this.resizeObserver = new ResizeObserver(() => this.resize());
    this.resizeObserver.observe(container);
    this.resize();
  }

  /** A ring for the table's edge and a small cross at its centre, for scale. */
  addTable() {
    const ring = [];
    for (let i = 0; i <= 96; i++) {
      const a = (i / 96) * 2 * Math.PI;
      ring.push(new THREE.Vector3(TABLE_RADIUS_MM * Math.cos(a), TABLE_RADIUS_MM * Math.sin(a), 0));
    }
    const material = new THREE.LineBasicMaterial({ color: 0x98a2b3 });
    this.scene.add(new THREE.Line(new THREE.BufferGeometry().setFromPoints(ring), material));
    const cross = [
      new THREE.Vector3(-10, 0, 0), new THREE.Vector3(10, 0, 0),
      new THREE.Vector3(0, -10, 0), new THREE.Vector3(0, 10, 0),
      new THREE.Vector3(0, 0, 0), new THREE.Vector3(0, 0, 10),
    ];
    this.scene.add(new THREE.LineSegments(new THREE.BufferGeometry().setFromPoints(cross), material));
  }

  allocate(capacity) {
    const positions = new Float32Array(3 * capacity);
    const colors = new Float32Array(3 * capacity);
    if (this.positions) {
      positions.set(this.positions.subarray(0, 3 * this.count));
      colors.set(this.colors.subarray(0, 3 * this.count));
    }
    this.positions = positions;
    this.colors = colors;
    this.capacity = capacity;
    const geometry = new THREE.BufferGeometry();
    this.positionAttr = new THREE.BufferAttribute(positions, 3).setUsage(THREE.DynamicDrawUsage);
    this.colorAttr = new THREE.BufferAttribute(colors, 3).setUsage(THREE.DynamicDrawUsage);
    geometry.setAttribute('position', this.positionAttr);
    geometry.setAttribute('color', this.colorAttr);
    geometry.setDrawRange(0, this.count);
    if (this.points) {
      this.points.geometry.dispose();
      this.points.geometry = geometry;
    } else {
      const material = new THREE.PointsMaterial({ size: 2, sizeAttenuation: false, vertexColors: true });
      this.points = new THREE.Points(geometry, material);
      // The draw range grows; a bounding sphere computed once would cull the cloud.
      this.points.frustumCulled = false;
      this.scene.add(this.points);
    }
  }

  /** Append n points: positions xyz float32 (mm), colors rgb uint8. */
  append(positions, colors, n) {
    if (n <= 0) return;
    if (this.count + n > this.capacity) {
      // More than expected (the server decimates to about 200 000): grow, copying.
      let capacity = this.capacity;
      while (capacity < this.count + n) capacity *= 2;
      this.allocate(capacity);
    }
    const start = this.count;
    this.positions.set(positions.subarray(0, 3 * n), 3 * start);
    const out = this.colors;
    for (let i = 0; i < 3 * n; i++) out[3 * start + i] = SRGB_TO_LINEAR[colors[i]];
    for (let i = 0; i < n; i++) {
      const x = positions[3 * i];
      const y = positions[3 * i + 1];
      const z = positions[3 * i + 2];
      if (x < this.min.x) this.min.x = x;
      if (y < this.min.y) this.min.y = y;
      if (z < this.min.z) this.min.z = z;
      if (x > this.max.x) this.max.x = x;
      if (y > this.max.y) this.max.y = y;
      if (z > this.max.z) this.max.z = z;
    }
    this.count += n;
    this.positionAttr.addUpdateRange(3 * start, 3 * n);
    this.colorAttr.addUpdateRange(3 * start, 3 * n);
    this.positionAttr.needsUpdate = true;
    this.colorAttr.needsUpdate = true;
    this.points.geometry.setDrawRange(0, this.count);
    this.requestDataRender();
  }

  /**
   * Render for new points, at most every DATA_RENDER_MS: while a scan runs the page then
   * costs the scanner's CPU little (a software-rendered WebGL frame of 200 000 points is
   * tens of milliseconds); turning the view renders at once.
   */
  requestDataRender() {
    if (this.dataTimer) return;
    const wait = Math.max(0, (this.lastDataRender || 0) + DATA_RENDER_MS - performance.now());
    this.dataTimer = setTimeout(() => {
      this.dataTimer = null;
      this.lastDataRender = performance.now();
      this.requestRender();
    }, wait);
  }

  /** Forget every point (points_reset). */
  clear() {
    this.count = 0;
    this.min.set(Infinity, Infinity, Infinity);
    this.max.set(-Infinity, -Infinity, -Infinity);
    this.points.geometry.setDrawRange(0, 0);
    this.requestRender();
  }

  /** The view of the whole table and a 200 mm tall object, from the front and above. */
  home() {
    this.look(new THREE.Vector3(0, 0, HEIGHT_MM / 2), Math.hypot(TABLE_RADIUS_MM, HEIGHT_MM / 2));
  }

  /** Frame the points received (or the table when there are none). */
  fit() {
    if (this.count === 0 || !Number.isFinite(this.min.x)) {
      this.home();
      return;
    }
    const center = this.min.clone().add(this.max).multiplyScalar(0.5);
    const radius = Math.max(10, this.min.distanceTo(this.max) / 2);
    this.look(center, radius);
  }

  look(target, radius) {
    const fov = THREE.MathUtils.degToRad(this.camera.fov);
    const distance = (radius / Math.sin(fov / 2)) * 1.1;
    // From the front (-y), a little to the side, 30 degrees above the table.
    const dir = new THREE.Vector3(0.35, -1, 0.6).normalize();
    this.camera.position.copy(target).addScaledVector(dir, distance);
    this.camera.near = Math.max(0.5, distance / 100);
    this.camera.far = distance * 20;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(target);
    this.controls.update();
    this.requestRender();
  }

  resize() {
    const w = this.container.clientWidth;
    const h = this.container.clientHeight;
    if (w === 0 || h === 0) return; // on a hidden tab: wait until it is shown
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  /** Render once at the next animation frame (many changes in one frame render once). */
  requestRender() {
    if (this.frameQueued) return;
    this.frameQueued = true;
    requestAnimationFrame(() => {
      this.frameQueued = false;
      if (this.container.clientWidth === 0) return; // hidden: resize() renders when shown
      this.renderer.render(this.scene, this.camera);
    });
  }
}
