// The Scan tab: the scan form, the job buttons, progress, the points-per-step chart and
// the live point cloud.

import { on, post } from './api.js';
import { applyJob } from './jobs.js';
import { laserColor, store } from './store.js';
import {
  adoptControl, baseName, byId, el, formatSeconds, isActive, isScanJob, setEnabled, setText, showError,
} from './ui.js';

const DEFAULT_STEPS = { laser: 200, structured: 12 };
let stepsEdited = false;

let viewer = null; // the PointViewer once three.js has loaded
let queued = []; // chunks that came before it
let pointCount = 0;

// Points per step of the current scan job, for the chart: index -> {points, per_laser}.
let chartJobId = null;
let perStep = [];
let chunkPerStep = []; // points received per step: the chart after a reload, when no step messages came
let chartTotal = 0;
let chartQueued = false;

// ------------------------------------------------------------------------------ form

function buildLasers(lasers) {
  const box = byId('scan-lasers');
  const names = lasers.map((l) => l.name).join('\n');
  if (box.dataset.names === names) return;
  box.dataset.names = names;
  box.replaceChildren();
  if (!lasers.length) box.append(el('span', { className: 'meta', textContent: 'none on this rig' }));
  for (const laser of lasers) {
    const input = adoptControl(el('input', { type: 'checkbox', name: 'scan-laser', value: laser.name, checked: true }));
    const label = el('label', { className: 'check laser' }, [input, el('span', { className: 'swatch' }), ` ${laser.name}`]);
    label.style.setProperty('--laser', laser.color || '#888888');
    box.append(label);
  }
  updateForm();
}

function updateForm() {
  const mode = byId('scan-mode').value;
  for (const input of document.querySelectorAll('input[name=scan-laser]')) setEnabled(input, mode === 'laser');
  const mesh = byId('scan-mesh').value;
  setEnabled(byId('scan-mesh-format'), mesh !== 'none');
  setEnabled(byId('scan-mesh-depth'), mesh === 'poisson');
}

function scanRequest() {
  const mode = byId('scan-mode').value;
  const steps = Number(byId('scan-steps').value);
  if (!Number.isInteger(steps) || steps < 1) throw new Error('The number of steps must be a whole number, 1 or more.');
  const lasers = [...document.querySelectorAll('input[name=scan-laser]')].filter((i) => i.checked).map((i) => i.value);
  if (mode === 'laser' && !lasers.length) throw new Error('Choose at least one laser for a laser scan.');
  const body = { mode, steps, lasers, keep_frames: byId('scan-keep-frames').checked, mesh: null };
  const session = byId('scan-session').value.trim();
  if (session) body.session = session;
  const method = byId('scan-mesh').value;
  if (method !== 'none') {
    const depth = Number(byId('scan-mesh-depth').value);
    body.mesh = { method, format: byId('scan-mesh-format').value, depth: Number.isInteger(depth) ? depth : 9 };
  }
  return body;
}

async function jobAction(path, body = {}) {
  try {
    applyJob(await post(path, body), 'http');
  } catch {
    // the banner says why
  }
}

// ---------------------------------------------------------------------------- points

function addPoints(chunk) {
  pointCount += chunk.n;
  setText(byId('point-count'), String(pointCount));
  chunkPerStep[chunk.step] = (chunkPerStep[chunk.step] || 0) + chunk.n;
  if (!perStep.length) drawChartSoon();
  if (viewer) {
    viewer.append(chunk.positions, chunk.colors, chunk.n);
  } else {
    // The views on the socket's buffer stay valid: keep them until the viewer exists.
    queued.push(chunk);
  }
}

function resetPoints() {
  pointCount = 0;
  chunkPerStep = [];
  setText(byId('point-count'), '0');
  queued = [];
  viewer?.clear();
}

function hasWebGL2() {
  try {
    return !!document.createElement('canvas').getContext('webgl2');
  } catch {
    return false;
  }
}

/** The three.js view (loaded on demand: the live tab need not wait for it), or the flat
 * 2D stand-in where WebGL 2 is missing or three.js fails. */
async function loadViewer() {
  const box = byId('scan-viewer');
  let why = 'this browser has no WebGL 2';
  if (hasWebGL2()) {
    try {
      const { PointViewer } = await import('./viewer.js');
      box.replaceChildren();
      viewer = new PointViewer(box);
    } catch (err) {
      console.warn('3D view:', err);
      why = err.message;
      viewer = null;
    }
  }
  if (!viewer) {
    const { FlatViewer } = await import('./flatviewer.js');
    box.replaceChildren(el('p', { className: 'viewer-msg viewer-note meta', textContent: `Simple view (${why}).` }));
    viewer = new FlatViewer(box);
  }
  for (const chunk of queued) viewer.append(chunk.positions, chunk.colors, chunk.n);
  queued = [];
}

// ----------------------------------------------------------------------------- chart

function resetChart(jobId) {
  chartJobId = jobId;
  perStep = [];
  chunkPerStep = [];
  chartTotal = 0;
  drawChartSoon();
}

function drawChartSoon() {
  if (chartQueued) return;
  chartQueued = true;
  requestAnimationFrame(() => {
    chartQueued = false;
    drawChart();
  });
}

/** Bars of points per step, stacked by laser in the lasers' colours. */
function drawChart() {
  const canvas = byId('scan-steps-chart');
  // Draw at the canvas' size on screen (sharp text, bars not stretched).
  const dpr = window.devicePixelRatio || 1;
  if (canvas.clientWidth > 0) {
    const w = Math.round(canvas.clientWidth * dpr);
    const h = Math.round(canvas.clientHeight * dpr);
    if (canvas.width !== w || canvas.height !== h) {
      canvas.width = w;
      canvas.height = h;
    }
  }
  const ctx = canvas.getContext('2d');
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  const W = canvas.width / dpr;
  const H = canvas.height / dpr;
  ctx.clearRect(0, 0, W, H);
  // Step messages say how many points each step found; without them (a reloaded page),
  // the points received per step (decimated for the page) stand in.
  const fromChunks = !perStep.length && chunkPerStep.length > 0;
  const steps = fromChunks ? chunkPerStep.map((points) => ({ points, per_laser: {} })) : perStep;
  const n = Math.max(chartTotal, steps.length);
  const left = 48;
  const bottom = H - 18;
  ctx.fillStyle = '#667085';
  ctx.font = '11px system-ui, sans-serif';
  if (n === 0) {
    ctx.fillText('No steps yet.', left, H / 2);
    return;
  }
  let top = 1;
  for (const s of steps) if (s && s.points > top) top = s.points;
  const barW = (W - left - 4) / n;
  for (let i = 0; i < steps.length; i++) {
    const s = steps[i];
    if (!s) continue;
    const x = left + i * barW;
    const parts = Object.entries(s.per_laser || {});
    let y = bottom;
    if (parts.length) {
      for (const [name, count] of parts) {
        const h = ((bottom - 8) * count) / top;
        ctx.fillStyle = laserColor(name);
        ctx.fillRect(x, y - h, Math.max(1, barW - (barW > 3 ? 1 : 0)), h);
        y -= h;
      }
    } else {
      const h = ((bottom - 8) * s.points) / top;
      ctx.fillStyle = '#2563eb';
      ctx.fillRect(x, y - h, Math.max(1, barW - (barW > 3 ? 1 : 0)), h);
    }
  }
  // Axes and labels: the largest step's count, and the step range.
  ctx.strokeStyle = '#98a2b3';
  ctx.beginPath();
  ctx.moveTo(left - 0.5, 6);
  ctx.lineTo(left - 0.5, bottom + 0.5);
  ctx.lineTo(W, bottom + 0.5);
  ctx.stroke();
  ctx.fillStyle = '#475467';
  ctx.textAlign = 'right';
  ctx.fillText(String(top), left - 4, 12);
  ctx.fillText('0', left - 4, bottom);
  ctx.textAlign = 'left';
  ctx.fillText('step 1', left, H - 4);
  ctx.textAlign = 'right';
  ctx.fillText(`step ${n}`, W - 2, H - 4);
  ctx.textAlign = 'left';
  if (fromChunks) ctx.fillText('points received by the page per step', left + 6, 12);
}

function onStep(msg) {
  if (store.job && store.job.id !== chartJobId) resetChart(store.job.id);
  if (typeof msg.total_points === 'number') setText(byId('scan-total-points'), String(msg.total_points));
  // Most steps carry no agreement figures: keep the last ones shown.
  if (msg.agreement) setText(byId('scan-agreement'), msg.agreement.summary || '—');
  // step null: a message with only the agreement over the steps so far.
  if (typeof msg.step !== 'number') return;
  if (typeof msg.total === 'number') chartTotal = msg.total;
  perStep[msg.step] = { points: msg.points || 0, per_laser: msg.per_laser || {} };
  drawChartSoon();
}

// ------------------------------------------------------------------------------ jobs

function resultWords(job) {
  const r = job.result;
  if (job.error && /^stopped\b/i.test(job.error)) return `Stopped: ${job.error.replace(/^stopped:?\s*/i, '')}; resume it from Sessions.`;
  if (job.error) return `Failed: ${job.error}`;
  if (!r) return 'Stopped; resume it from Sessions.';
  if (r.complete) return `Complete with ${r.points} points.`;
  return `Stopped${r.stopped_by ? `: ${r.stopped_by}` : ''}; resume it from Sessions.`;
}

const DOWNLOADS = [
  ['cloud', 'Point cloud'],
  ['preview', 'Preview picture'],
  ['report', 'Report'],
  ['mesh', 'Mesh'],
];

function showDownloads(files) {
  const box = byId('scan-downloads');
  // The same files again (the job is announced by `finished` and again by `state`): keep
  // the links, so that one being clicked is not replaced under the pointer.
  const key = JSON.stringify(files || {});
  if (box.dataset.files === key) return;
  box.dataset.files = key;
  box.replaceChildren();
  for (const [kind, words] of DOWNLOADS) {
    const url = files?.[kind];
    if (!url) continue;
    const name = baseName(url);
    box.append(el('a', { className: 'download', href: url, download: name, textContent: `${words} (${name})`, dataset: { kind } }));
    if (kind === 'report') {
      box.append(el('a', { className: 'open-report', href: url, target: '_blank', rel: 'noopener', textContent: 'open the report' }));
    }
  }
}

function onJob(job) {
  const active = isActive(job);
  setEnabled(byId('scan-start'), !active);
  setEnabled(byId('scan-pause'), active && job.state === 'running');
  setEnabled(byId('scan-resume'), active && job.state === 'paused');
  setEnabled(byId('scan-stop'), active && (job.state === 'running' || job.state === 'paused'));
  if (!isScanJob(job)) return;

  if (job.id !== chartJobId) resetChart(job.id);
  // The job's count of points found (undecimated); step messages update it in between.
  if (typeof job.points === 'number') setText(byId('scan-total-points'), String(job.points));
  const progress = byId('scan-progress');
  progress.max = Math.max(1, job.total || 1);
  progress.value = job.done || 0;
  const steps = job.total ? `${job.done || 0}/${job.total} steps` : 'starting';
  let eta = '';
  if (job.state === 'paused') eta = ', paused';
  else if (job.state === 'stopping') eta = ', stopping';
  else if (job.state === 'done') eta = '';
  else if (typeof job.eta_s === 'number') eta = `, ${formatSeconds(job.eta_s)} left`;
  setText(byId('scan-eta'), steps + eta);

  if (job.state === 'done') {
    const result = byId('scan-result');
    result.textContent = resultWords(job);
    result.className = `verdict ${job.result?.complete ? 'pass' : 'fail'}`;
    showDownloads(job.result?.files);
  } else {
    setText(byId('scan-result'), job.session ? `Scanning into session ${job.session}…` : '');
    byId('scan-result').className = 'verdict';
    byId('scan-downloads').replaceChildren();
    delete byId('scan-downloads').dataset.files;
  }
}

// ------------------------------------------------------------------------------ init

export function init() {
  byId('scan-mode').addEventListener('change', () => {
    const mode = byId('scan-mode').value;
    if (!stepsEdited) byId('scan-steps').value = String(DEFAULT_STEPS[mode] ?? 200);
    updateForm();
  });
  byId('scan-steps').addEventListener('input', () => { stepsEdited = true; });
  byId('scan-mesh').addEventListener('change', updateForm);

  byId('scan-start').addEventListener('click', async () => {
    let body;
    try {
      body = scanRequest();
    } catch (err) {
      showError(err.message);
      return;
    }
    setEnabled(byId('scan-start'), false);
    try {
      applyJob(await post('/api/scan', body), 'http');
    } catch {
      setEnabled(byId('scan-start'), !isActive(store.job));
    }
  });
  byId('scan-pause').addEventListener('click', () => jobAction('/api/job/pause'));
  byId('scan-resume').addEventListener('click', () => jobAction('/api/job/resume'));
  byId('scan-stop').addEventListener('click', () => jobAction('/api/job/stop'));
  byId('scan-fit').addEventListener('click', () => viewer?.fit());

  on('state', (state) => {
    buildLasers(state.rig?.lasers || []);
    // Structured light needs a projector (the simulator has one with `triscan ui --sim --projector`).
    const structured = byId('scan-mode').querySelector('option[value=structured]');
    structured.disabled = !state.rig?.has_projector;
    structured.textContent = state.rig?.has_projector
      ? 'Structured light (projector)' : 'Structured light (this rig has no projector)';
  });
  on('jobchange', (job) => onJob(job));
  on('newjob', (job) => {
    // A new scan starts from nothing (the server also says points_reset).
    if (isScanJob(job)) {
      resetPoints();
      resetChart(job.id);
      setText(byId('scan-total-points'), '0');
      setText(byId('scan-agreement'), '—');
    }
  });
  on('step', onStep);
  on('points', addPoints);
  on('points_reset', resetPoints);
  on('finished', (msg) => {
    if (isScanJob(msg.job) && viewer && !viewer.userMoved) viewer.fit();
  });
  updateForm();
  drawChart();
  loadViewer();
  // Redraw at the new width, e.g. when the Scan tab is shown.
  new ResizeObserver(() => drawChartSoon()).observe(byId('scan-steps-chart'));
}
