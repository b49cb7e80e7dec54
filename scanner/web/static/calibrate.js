// The calibration wizard: start a calibration, place the board when asked (Capture, or
// the server captures by itself when the board is held still: auto_capture), watch each
// view's result and the image coverage, and read the checks at the end.

import { emit, on, post } from './api.js';
import { applyJob } from './jobs.js';
import { store } from './store.js';
import {
  baseName, byId, el, formatNumber, isActive, isCalibrationJob, setEnabled, setText, showError,
} from './ui.js';

let boardEdited = false; // the person typed a board spec: stop copying the server's
let calJobId = null; // the calibration whose views are listed
let pending = null; // the place_board (or job.waiting) being answered, or null
let coverage = null; // the last view_result's coverage and corners, to draw
let corners = [];
let cornersFound = false;

// --------------------------------------------------------------------------- drawing

function imageSize() {
  const size = store.rig?.camera?.size;
  if (Array.isArray(size) && size[0] > 0 && size[1] > 0) return size;
  return [640, 480];
}

/** The coverage grid (darker = more views had corners there) over the image outline. */
function drawCoverage() {
  const canvas = byId('cal-coverage');
  const ctx = canvas.getContext('2d');
  const [w, h] = imageSize();
  const margin = 12;
  const scale = Math.min((canvas.width - 2 * margin) / w, (canvas.height - 2 * margin) / h);
  const ox = (canvas.width - w * scale) / 2;
  const oy = (canvas.height - h * scale) / 2;
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.fillStyle = '#ffffff';
  ctx.fillRect(ox, oy, w * scale, h * scale);

  if (coverage && coverage.cols > 0 && coverage.rows > 0) {
    const { cols, rows } = coverage;
    const counts = coverage.counts || [];
    const cw = (w * scale) / cols;
    const ch = (h * scale) / rows;
    const top = Math.max(3, ...counts);
    ctx.font = `${Math.max(10, Math.min(16, ch / 3))}px system-ui, sans-serif`;
    ctx.textAlign = 'center';
    ctx.textBaseline = 'middle';
    for (let r = 0; r < rows; r++) {
      for (let c = 0; c < cols; c++) {
        const n = counts[r * cols + c] || 0;
        const x = ox + c * cw;
        const y = oy + r * ch;
        if (n > 0) {
          ctx.fillStyle = `rgba(37, 99, 235, ${(0.15 + 0.7 * Math.min(1, n / top)).toFixed(3)})`;
          ctx.fillRect(x, y, cw, ch);
        }
        ctx.strokeStyle = '#d0d5dd';
        ctx.lineWidth = 1;
        ctx.strokeRect(x + 0.5, y + 0.5, cw - 1, ch - 1);
        if (cw > 18 && ch > 14) {
          ctx.fillStyle = n / top > 0.5 ? '#ffffff' : '#475467';
          ctx.fillText(String(n), x + cw / 2, y + ch / 2);
        }
      }
    }
  }

  // The last view's corners.
  ctx.fillStyle = cornersFound ? '#16a34a' : '#ea580c';
  for (const [u, v] of corners) {
    ctx.beginPath();
    ctx.arc(ox + u * scale, oy + v * scale, 2.5, 0, 2 * Math.PI);
    ctx.fill();
  }

  ctx.strokeStyle = '#101828';
  ctx.lineWidth = 2;
  ctx.strokeRect(ox, oy, w * scale, h * scale);
}

// -------------------------------------------------------------------------- wording

function boardWords(board) {
  if (!board) return 'detection off (the calibration turns it on)';
  if (board.found) {
    // corners: a count (or, per API.md's looser wording, the corner list).
    const n = Array.isArray(board.corners) ? board.corners.length : Number(board.corners) || 0;
    return `found (${n} corners)${board.still ? ', held still' : ', moving'}`;
  }
  return `not found: ${board.reason || 'no board in view'}`;
}

function viewWords(v) {
  const n = v.done ?? (v.index ?? 0) + 1;
  let where = '';
  if (v.phase === 'table') {
    where = typeof v.angle_deg === 'number' ? ` (table at ${formatNumber(v.angle_deg, 1)}°)` : ' (table)';
  } else if (v.phase === 'projector') {
    where = typeof v.decoded_fraction === 'number'
      ? ` (patterns decoded on ${Math.round(100 * v.decoded_fraction)}% of the image)` : ' (projector)';
  }
  if (v.found) return `view ${n}${where}: ${(v.corners || []).length} corners`;
  return `view ${n}${where}: board not found: ${v.reason || 'no reason given'}`;
}

// --------------------------------------------------------------------------- views

function resetViews() {
  byId('cal-views-list').replaceChildren();
  coverage = null;
  corners = [];
  byId('cal-result-box').hidden = true;
  byId('cal-results').tBodies[0].replaceChildren();
  drawCoverage();
}

function onViewResult(v) {
  const li = el('li', { className: `view-result ${v.found ? 'pass' : 'fail'}`, textContent: viewWords(v) });
  byId('cal-views-list').append(li);
  li.scrollIntoView({ block: 'nearest' });
  if (v.coverage) coverage = v.coverage;
  corners = Array.isArray(v.corners) ? v.corners : [];
  cornersFound = !!v.found;
  drawCoverage();
  if (typeof v.total === 'number' && v.total > 0) {
    byId('cal-progress').max = v.total;
    byId('cal-progress').value = v.done ?? 0;
  }
  // The view is captured: the placement is answered.
  setPending(null);
}

// ---------------------------------------------------------------- placing the board

function setPending(place) {
  pending = place;
  if (place?.text) setText(byId('cal-instruction'), place.text);
  updateButtons();
}

function placementKey(place) {
  return place ? `${place.what}:${place.index}` : '';
}

// --------------------------------------------------------------------------- results

function renderResult(result) {
  const box = byId('cal-result-box');
  const tbody = byId('cal-results').tBodies[0];
  tbody.replaceChildren();
  for (const check of result.checks || []) {
    const unit = check.unit ? ` ${check.unit}` : '';
    tbody.append(el('tr', { className: `check ${check.pass ? 'pass' : 'fail'}` }, [
      el('td', { textContent: check.name ?? '' }),
      el('td', { textContent: check.value === null || check.value === undefined ? '—' : `${formatNumber(check.value)}${unit}` }),
      el('td', { textContent: check.limit === null || check.limit === undefined ? '—' : `${formatNumber(check.limit)}${unit}` }),
      el('td', { textContent: check.words ?? '' }),
    ]));
  }
  const passed = result.passed ?? (result.checks || []).every((c) => c.pass);
  const verdict = byId('cal-passed');
  verdict.textContent = passed ? 'Calibration passed' : 'Calibration failed';
  verdict.className = `verdict ${passed ? 'pass' : 'fail'}`;

  const notes = byId('cal-notes');
  notes.replaceChildren(...(result.notes || []).map((n) => el('li', { textContent: n })));

  const file = byId('cal-file');
  if (result.file) {
    file.href = result.file;
    file.download = baseName(result.file);
    file.textContent = `Download the calibration file (${baseName(result.file)})`;
    file.hidden = false;
  } else {
    file.hidden = true;
  }
  const img = byId('cal-report');
  if (result.report) {
    img.src = result.report;
    img.hidden = false;
  } else {
    img.removeAttribute('src');
    img.hidden = true;
  }
  box.hidden = false;
  setText(byId('cal-instruction'), passed
    ? 'Done: the calibration passed every check and is saved.'
    : 'Done, but some checks failed: see the table; calibrate again with more or better views.');
}

// ---------------------------------------------------------------------------- jobs

function updateButtons() {
  const job = store.job;
  const active = isActive(job);
  setEnabled(byId('cal-start'), !active);
  setEnabled(byId('cal-stop'), active && job.state !== 'stopping');
  setEnabled(byId('cal-capture'), !!pending && active && isCalibrationJob(job));
}

function onJob(job) {
  if (!isCalibrationJob(job)) {
    setPending(null);
    updateButtons();
    return;
  }
  if (job.id !== calJobId) {
    calJobId = job.id;
    resetViews();
  }
  if (job.total > 0) {
    byId('cal-progress').max = job.total;
    byId('cal-progress').value = job.done || 0;
  }
  if (!isActive(job)) {
    setPending(null);
    if (job.result && Array.isArray(job.result.checks) && job.result.checks.length) renderResult(job.result);
    else if (job.error) setText(byId('cal-instruction'), `Calibration failed: ${job.error}`);
    else {
      // Stopped: the result has no checks, its notes say why ("stopped: ...").
      const why = (job.result?.notes || []).join(' ');
      setText(byId('cal-instruction'), /^stopped/i.test(why) ? `Calibration ${why}` : `Calibration stopped${why ? `: ${why}` : '.'}`);
    }
  } else if (job.waiting) {
    if (placementKey(job.waiting) !== placementKey(pending)) setPending(job.waiting);
  } else if (job.waiting === null && pending) {
    setPending(null);
  }
  updateButtons();
}

// ---------------------------------------------------------------------------- init

async function start() {
  const views = Number(byId('cal-views').value);
  if (!Number.isInteger(views) || views < 1) {
    showError('The number of views must be a whole number, 1 or more.');
    return;
  }
  const board = byId('cal-board').value.trim();
  const heightText = byId('cal-origin-height').value.trim();
  const height = heightText === '' ? null : Number(heightText);
  if (height !== null && !Number.isFinite(height)) {
    showError('The board origin height must be a number of millimetres (or empty).');
    return;
  }
  setEnabled(byId('cal-start'), false);
  setText(byId('cal-instruction'), 'Starting the calibration…');
  try {
    // The live view shows the corners found (or why not) while the person places the board.
    emit('live', await post('/api/live', { overlay: { board: true }, board }));
    const job = await post('/api/calibrate', {
      kind: byId('cal-kind').value,
      views,
      board,
      origin_height_mm: height,
      auto_capture: byId('cal-auto').checked,
    });
    applyJob(job, 'http');
  } catch (err) {
    setText(byId('cal-instruction'), `Not started: ${err.message}`);
  } finally {
    updateButtons();
  }
}

export function init() {
  byId('cal-board').addEventListener('input', () => { boardEdited = true; });
  byId('cal-start').addEventListener('click', start);
  byId('cal-capture').addEventListener('click', async () => {
    setEnabled(byId('cal-capture'), false);
    try {
      applyJob(await post('/api/calibrate/capture', {}), 'http');
    } catch {
      updateButtons();
    }
  });
  byId('cal-stop').addEventListener('click', async () => {
    try {
      applyJob(await post('/api/job/stop', {}), 'http');
    } catch {
      // shown in the banner
    }
  });

  on('state', (state) => {
    if (!boardEdited && state.live?.board) byId('cal-board').value = state.live.board;
    const projector = byId('cal-kind').querySelector('option[value=projector]');
    projector.textContent = state.rig?.has_projector ? 'Projector' : 'Projector (this rig has none)';
    byId('cal-origin-height').placeholder = 'optional';
    byId('cal-origin-height').title = state.rig?.kind === 'simulator'
      ? 'Leave empty: the simulator knows its own board height' : 'Height of the board origin above the table, mm';
    drawCoverage();
  });
  on('live', (live) => {
    if (!boardEdited && live.board) byId('cal-board').value = live.board;
  });
  on('jobchange', onJob);
  on('place_board', (place) => setPending(place));
  on('view_result', onViewResult);
  on('failed', (msg) => {
    if (isCalibrationJob(store.job)) setText(byId('cal-instruction'), `Calibration failed: ${msg.error}`);
  });
  on('frame', (header) => {
    const board = header.board || null;
    const status = byId('cal-board-status');
    setText(status, boardWords(board));
    status.className = board ? (board.found ? 'found' : 'not-found') : '';
  });
  drawCoverage();
  updateButtons();
}
