// The live camera view: one /ws/camera socket feeds whichever camera canvas is on the
// tab shown.  It measures frames per second and latency in the page, for the person
// (#camera-fps) and for the benchmark (window.triscanStats).

import { connectCamera, emit } from './api.js';
import { store } from './store.js';
import { byId, setText } from './ui.js';

// Which canvas shows the stream on which tab.
const CANVAS_FOR_PAGE = { live: 'camera-view', calibrate: 'cal-camera-view', scan: 'scan-camera-view' };

// Read by the benchmark: frames drawn, fps over the last ~2 s, the last 200 latencies.
const stats = { frames: 0, fps: 0, latency_ms: [], lastSeq: null };
window.triscanStats = stats;

const drawTimes = []; // performance.now() of each drawn frame, the last ~2 s
let lastLabel = 0;

function measure(header, first) {
  const now = performance.now();
  drawTimes.push(now);
  while (drawTimes.length > 2 && now - drawTimes[0] > 2000) drawTimes.shift();
  stats.frames += 1;
  stats.lastSeq = header.seq ?? null;
  const span = (drawTimes[drawTimes.length - 1] - drawTimes[0]) / 1000;
  stats.fps = drawTimes.length > 1 && span > 0 ? (drawTimes.length - 1) / span : 0;
  // The first frame of a connection can be one the server kept from before anyone
  // watched (seconds old): it says nothing about the latency of the stream.
  if (typeof header.t_ms === 'number' && !first) {
    stats.latency_ms.push(Date.now() - header.t_ms);
    if (stats.latency_ms.length > 200) stats.latency_ms.shift();
  }
  // Words at most 4 times a second: text layout on every frame costs more than the frame.
  if (now - lastLabel > 250) {
    lastLabel = now;
    const lat = stats.latency_ms.length ? `, ${Math.round(stats.latency_ms[stats.latency_ms.length - 1])} ms` : '';
    setText(byId('camera-fps'), `${stats.fps.toFixed(1)} fps${lat}`);
  }
}

function showBusy(busy, error) {
  // A camera error (no picture) says more than "busy"; the job's reason otherwise.
  const text = error ? `camera: ${error}` : busy ? String(busy) : '';
  setText(byId('camera-busy'), busy ? String(busy) : '');
  for (const overlay of document.querySelectorAll('.camera-busy')) {
    setText(overlay, text);
    overlay.hidden = !text;
  }
}

async function onFrame(header, jpeg, first) {
  showBusy(header.busy, header.error);
  emit('frame', header); // the calibration tab words header.board
  const canvas = byId(CANVAS_FOR_PAGE[store.page]);
  if (!canvas || document.hidden || jpeg.byteLength === 0) {
    // Nobody can see it: skip decoding, and slow the stream down to a trickle that
    // still keeps the busy text and board status fresh.
    await new Promise((r) => setTimeout(r, 250));
    return;
  }
  const bitmap = await createImageBitmap(new Blob([jpeg], { type: 'image/jpeg' }));
  try {
    if (canvas.width !== bitmap.width || canvas.height !== bitmap.height) {
      canvas.width = bitmap.width;
      canvas.height = bitmap.height;
    }
    canvas.getContext('2d').drawImage(bitmap, 0, 0);
  } finally {
    bitmap.close();
  }
  measure(header, first);
}

export function init() {
  connectCamera(onFrame);
  // When frames stop (a job holds the camera, the socket is down), say so instead of
  // leaving the last rate standing.
  setInterval(() => {
    const last = drawTimes[drawTimes.length - 1];
    if (last !== undefined && performance.now() - last > 2000) {
      drawTimes.length = 0;
      stats.fps = 0;
      setText(byId('camera-fps'), 'no frames');
    }
  }, 1000);
}
