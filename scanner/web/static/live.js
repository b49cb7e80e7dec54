// The "Camera & devices" tab: lasers, overlays, stripe extraction, the camera's own
// controls, the turntable and saving the device profile.

import { emit, getJSON, on, post } from './api.js';
import { store } from './store.js';
import { adoptControl, byId, debounce, el, formatNumber, setEnabled, setText, showError } from './ui.js';

// While a job runs it owns the lasers, the table and the camera: the server refuses
// changes to them, so their inputs are disabled until it is done.
let jobActive = false;
let lastControls = [];

// ------------------------------------------------------------------------------ lasers

function buildLasers(lasers) {
  const box = byId('laser-toggles');
  const names = lasers.map((l) => l.name).join('\n');
  if (box.dataset.names === names) return; // unchanged rig: keep the elements
  box.dataset.names = names;
  box.replaceChildren();
  if (!lasers.length) {
    box.append(el('p', { className: 'meta', textContent: 'This rig has no lasers.' }));
    return;
  }
  for (const laser of lasers) {
    const input = adoptControl(el('input', { type: 'checkbox', id: `laser-${laser.name}` }), !jobActive);
    input.dataset.laser = laser.name;
    input.addEventListener('change', () => toggleLaser(laser.name, input.checked));
    const label = el('label', { className: 'check laser' }, [
      input, el('span', { className: 'swatch' }), ` ${laser.name} laser`,
    ]);
    label.style.setProperty('--laser', laser.color || '#888888');
    box.append(label);
  }
}

async function toggleLaser(name, onState) {
  try {
    const answer = await post('/api/lasers', { name, on: onState });
    if (store.live) store.live.lasers_on = answer.lasers_on;
  } catch {
    // the banner says why; show the lasers as they really are
  }
  applyLive(store.live);
}

// -------------------------------------------------------------------- live settings

const OVERLAYS = ['stripes', 'saturation', 'volume'];
let lastLineInput = 0; // the person is dragging a slider: do not move it under them

function applyLive(live) {
  if (!live) return;
  for (const input of byId('laser-toggles').querySelectorAll('input[data-laser]')) {
    input.checked = (live.lasers_on || []).includes(input.dataset.laser);
  }
  for (const key of OVERLAYS) {
    const input = byId(`overlay-${key}`);
    if (input) input.checked = !!live.overlay?.[key];
  }
  if (Date.now() - lastLineInput > 1000 && live.line) {
    setSlider('line-min-contrast', live.line.min_contrast);
    setSlider('line-max-width', live.line.max_width);
  }
  if (typeof live.table_deg === 'number') setText(byId('table-angle'), live.table_deg.toFixed(1));
}

function setSlider(id, value) {
  if (typeof value !== 'number') return;
  byId(id).value = String(value);
  setText(byId(`${id}-value`), formatNumber(value, 1));
}

/** POST /api/live with part of the settings; the answer (Live) updates every tab. */
async function postLive(body) {
  try {
    const live = await post('/api/live', body);
    emit('live', live);
  } catch {
    applyLive(store.live);
  }
}

const sendLine = debounce(() => {
  postLive({
    line: {
      min_contrast: Number(byId('line-min-contrast').value),
      max_width: Number(byId('line-max-width').value),
    },
  });
}, 150);

// ------------------------------------------------------------------ camera controls

function prettyName(name) {
  return String(name).replace(/_/g, ' ');
}

let controlKeys = '';
const controlRows = new Map(); // name -> {row, input, output}
let pendingValues = {}; // changed since the last POST
let sendingValues = false;

function controlKey(list) {
  return list.map((c) => `${c.name}:${c.kind}:${c.kind === 'menu' ? Object.keys(c.menu || {}).join(',') : ''}`).join('|');
}

function makeControlRow(c) {
  const label = el('label', { textContent: prettyName(c.name) });
  let input = null;
  let output = null;
  const id = `cc-${c.name}`;
  if (c.kind === 'integer') {
    input = el('input', { type: 'range', id });
    output = el('output', { className: 'value' });
    input.addEventListener('input', () => {
      setText(output, input.value);
      queueValue(c.name, Number(input.value));
    });
  } else if (c.kind === 'boolean') {
    input = el('input', { type: 'checkbox', id });
    // Sent as 0/1: the server takes numbers (or menu labels), not JSON booleans.
    input.addEventListener('change', () => queueValue(c.name, input.checked ? 1 : 0));
  } else if (c.kind === 'menu') {
    input = el('select', { id });
    for (const [key, words] of Object.entries(c.menu || {})) {
      input.append(el('option', { value: key, textContent: words }));
    }
    input.addEventListener('change', () => {
      const n = Number(input.value);
      queueValue(c.name, Number.isNaN(n) ? input.value : n);
    });
  } else if (c.kind === 'button') {
    input = el('button', { type: 'button', id, textContent: prettyName(c.name) });
    input.addEventListener('click', () => queueValue(c.name, 1));
  } else {
    output = el('output', { className: 'value' });
  }
  if (input) {
    input.dataset.control = c.name;
    label.htmlFor = id;
  }
  const row = el('div', { className: `control-row kind-${c.kind}` },
    [c.kind === 'button' ? el('span') : label, input, output]);
  return { row, input, output };
}

function updateControlRow(parts, c) {
  const { row, input, output } = parts;
  row.classList.toggle('inactive', !!c.inactive);
  row.title = [
    c.default !== undefined && c.default !== null ? `default ${c.default}` : '',
    c.inactive ? 'inactive: another setting overrides it' : '',
    c.writable === false ? 'read only' : '',
  ].filter(Boolean).join('; ');
  const editing = c.name in pendingValues; // changed again since that POST: keep the person's value
  if (input) {
    adoptControl(input, c.writable !== false && !jobActive);
    if (c.kind === 'integer') {
      if (c.minimum !== undefined && c.minimum !== null) input.min = String(c.minimum);
      if (c.maximum !== undefined && c.maximum !== null) input.max = String(c.maximum);
      input.step = String(c.step || 1);
      if (!editing && c.value !== undefined && c.value !== null) input.value = String(c.value);
    } else if (c.kind === 'boolean') {
      if (!editing) input.checked = !!c.value;
    } else if (c.kind === 'menu') {
      if (!editing && c.value !== undefined && c.value !== null) input.value = String(c.value);
    }
  }
  if (output) {
    if (c.kind === 'integer') {
      if (!editing) setText(output, String(c.value ?? ''));
    } else {
      setText(output, String(c.value ?? '—'));
    }
  }
}

function renderControls(list) {
  const box = byId('camera-controls');
  list = Array.isArray(list) ? list : [];
  lastControls = list;
  const key = controlKey(list);
  if (key !== controlKeys) {
    controlKeys = key;
    controlRows.clear();
    box.replaceChildren();
    if (!list.length) box.append(el('p', { className: 'meta', textContent: 'This camera has no controls to set.' }));
    for (const c of list) {
      const parts = makeControlRow(c);
      controlRows.set(c.name, parts);
      box.append(parts.row);
    }
  }
  for (const c of list) updateControlRow(controlRows.get(c.name), c);
}

function queueValue(name, value) {
  pendingValues[name] = value;
  sendValues();
}

const sendValues = debounce(async () => {
  if (sendingValues) {
    sendValues(); // one POST at a time: try again once this one is answered
    return;
  }
  const values = pendingValues;
  pendingValues = {};
  if (!Object.keys(values).length) return;
  sendingValues = true;
  try {
    // The answer carries the values read back from the camera: show those, not ours.
    const answer = await post('/api/camera/controls', { values });
    renderControls(answer.controls);
  } catch {
    loadControls();
  } finally {
    sendingValues = false;
  }
}, 150);

async function loadControls() {
  try {
    const answer = await getJSON('/api/camera/controls');
    renderControls(answer.controls);
  } catch (err) {
    setText(byId('camera-controls'), `The camera's controls could not be read: ${err.message}`);
    controlKeys = '';
  }
}

// ------------------------------------------------------------------------ turntable

async function moveTable(body) {
  const buttons = ['table-jog-minus', 'table-jog-plus', 'table-home'].map(byId);
  buttons.forEach((b) => setEnabled(b, false)); // one move at a time
  try {
    const answer = await post('/api/table', body);
    if (store.live) store.live.table_deg = answer.table_deg;
    if (typeof answer.table_deg === 'number') setText(byId('table-angle'), answer.table_deg.toFixed(1));
  } catch {
    // shown in the banner
  } finally {
    buttons.forEach((b) => setEnabled(b, !jobActive));
  }
}

function jogStep() {
  const step = Number(byId('table-jog-step').value);
  return Number.isFinite(step) && step > 0 ? step : null;
}

// ----------------------------------------------------------------------------- init

export function init() {
  for (const key of OVERLAYS) {
    byId(`overlay-${key}`).addEventListener('change', (ev) => {
      postLive({ overlay: { [key]: ev.target.checked } });
    });
  }
  for (const id of ['line-min-contrast', 'line-max-width']) {
    const input = byId(id);
    input.addEventListener('input', () => {
      lastLineInput = Date.now();
      setText(byId(`${id}-value`), input.value);
      sendLine();
    });
  }

  byId('table-jog-minus').addEventListener('click', () => {
    const step = jogStep();
    if (step === null) showError('The turntable step must be a number of degrees above 0.');
    else moveTable({ by_deg: -step });
  });
  byId('table-jog-plus').addEventListener('click', () => {
    const step = jogStep();
    if (step === null) showError('The turntable step must be a number of degrees above 0.');
    else moveTable({ by_deg: step });
  });
  byId('table-home').addEventListener('click', () => moveTable({ to_deg: 0 }));

  byId('save-profile').addEventListener('click', async () => {
    setText(byId('profile-status'), 'saving…');
    try {
      const answer = await post('/api/profile', {});
      setText(byId('profile-status'), `saved to ${answer.path}`);
    } catch (err) {
      setText(byId('profile-status'), `not saved: ${err.message}`);
    }
  });

  // A job starts with the lasers off (the server switches them off for it).
  let lasersOffFor = null;
  on('jobchange', (job) => {
    const active = !!job && job.state !== 'done';
    if (active !== jobActive) {
      jobActive = active;
      for (const input of byId('laser-toggles').querySelectorAll('input[data-laser]')) setEnabled(input, !active);
      for (const id of ['table-jog-minus', 'table-jog-plus', 'table-home', 'save-profile']) setEnabled(byId(id), !active);
      renderControls(lastControls);
    }
    if (job && job.state !== 'done' && job.id !== lasersOffFor && store.live) {
      lasersOffFor = job.id;
      store.live.lasers_on = [];
      applyLive(store.live);
    }
  });

  on('state', (state) => {
    lasersOffFor = state.job?.id ?? null; // the state says which lasers are on now
    buildLasers(state.rig?.lasers || []);
    applyLive(state.live);
    loadControls(); // also after a reconnect: the server may have restarted with another camera
  });
  on('live', (live) => applyLive(live));
  on('camera_controls', (msg) => renderControls(msg.controls));
}
