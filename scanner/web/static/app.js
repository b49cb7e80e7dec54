// triscan ui: the page's entry module.  It keeps the shared store in step with the
// server's messages, draws the header (rig, control lock, job line), switches tabs by the
// URL hash and starts each tab's module.

import { connectEvents, emit, getClientId, getJSON, on, post } from './api.js';
import * as calibrate from './calibrate.js';
import * as camera from './camera.js';
import { applyJob, applyProgress } from './jobs.js';
import * as live from './live.js';
import * as scan from './scan.js';
import * as sessions from './sessions.js';
import { inControl, store } from './store.js';
import {
  addNote, byId, el, formatSeconds, hideError, isActive, isCalibrationJob, setText, setWatching, showError,
} from './ui.js';

const PAGES = ['live', 'calibrate', 'scan', 'sessions'];

// ---------------------------------------------------------------------------- routing

function showPage() {
  const name = location.hash.replace(/^#/, '');
  const page = PAGES.includes(name) ? name : 'live';
  store.page = page;
  for (const section of document.querySelectorAll('section.page')) {
    section.hidden = section.dataset.page !== page;
  }
  for (const link of document.querySelectorAll('nav a[data-page]')) {
    const current = link.dataset.page === page;
    link.classList.toggle('active', current);
    if (current) link.setAttribute('aria-current', 'page');
    else link.removeAttribute('aria-current');
  }
  emit('page', page);
}

// ------------------------------------------------------------------------ control lock

let taking = false;
let holderKnown = false; // the hello comes before the state that says who holds the lock

async function takeControl() {
  taking = true;
  try {
    const answer = await post('/api/control', {});
    store.holder = answer.holder ?? null;
  } catch {
    // the banner says why
  } finally {
    taking = false;
    showControl();
  }
}

function showControl() {
  const status = byId('control-status');
  const take = byId('take-control');
  if (store.client === null || !holderKnown) {
    setText(status, 'Connecting…');
    take.hidden = true;
    setWatching(false);
    return;
  }
  if (store.holder === null || store.holder === undefined) {
    // Nobody controls the scanner: this tab takes the lock, so the control line is true
    // and a second tab opened later watches.
    setText(status, 'Connecting…');
    take.hidden = true;
    setWatching(false);
    if (!taking) takeControl();
    return;
  }
  const mine = inControl();
  setText(status, mine ? 'You control the scanner' : 'Watching — another tab controls the scanner');
  take.hidden = mine;
  setWatching(!mine);
}

// ---------------------------------------------------------------------------- job line

function jobLine(job) {
  if (!isActive(job)) return 'idle';
  const parts = [`${job.kind} ${job.state}`];
  if (job.total) parts.push(`${job.done || 0}/${job.total}`);
  if (job.waiting) parts.push('waiting for the board');
  else if (job.state === 'running' && typeof job.eta_s === 'number') parts.push(`${formatSeconds(job.eta_s)} left`);
  return parts.join(', ');
}

// ------------------------------------------------------------------------------ state

function showCalibration(cal) {
  setText(byId('calibration-info'), cal ? `· calibration: ${cal.source || cal.path || 'none'}` : '');
}

function applyState(state) {
  store.state = state;
  store.rig = state.rig || null;
  store.live = state.live || null;
  store.holder = state.control?.holder ?? null;
  holderKnown = true;
  setText(byId('rig-describe'), state.rig?.describe || '');
  setText(byId('version'), state.version ? `triscan ${state.version}` : '');
  showCalibration(state.calibration);
  const notes = byId('rig-notes');
  notes.replaceChildren(...(state.rig?.notes || []).map((n) => el('li', { textContent: n })));
  notes.hidden = !notes.children.length;
  showControl();
}

// ------------------------------------------------------------------------------- init

function init() {
  byId('error-dismiss').addEventListener('click', hideError);
  byId('take-control').addEventListener('click', takeControl);
  window.addEventListener('hashchange', showPage);

  // The store first: the tab modules registered below read it in their own handlers.
  on('hello', (msg) => {
    store.client = msg.client;
    holderKnown = false;
    showControl();
  });
  on('state', applyState);
  on('state', (state) => applyJob(state.job || null, 'state'));
  on('control', (msg) => {
    store.holder = msg.holder ?? null;
    holderKnown = true;
    showControl();
  });
  on('live', (liveState) => {
    store.live = { ...(store.live || {}), ...liveState };
    delete store.live.type;
  });
  on('job', (msg) => applyJob(msg, 'ws'));
  on('finished', (msg) => applyJob(msg.job, 'ws'));
  on('progress', applyProgress);
  on('step', (msg) => {
    // A step message with step null only brings the lasers' agreement: its done/total
    // may be older than the progress already shown.
    const counted = msg.step !== null && msg.step !== undefined;
    applyProgress(counted ? { done: msg.done, total: msg.total, points: msg.total_points }
      : { points: msg.total_points });
  });
  on('jobchange', (job) => setText(byId('job-status'), jobLine(job)));
  on('warning', (msg) => addNote(msg.message));
  on('failed', (msg) => showError(msg.error));
  on('finished', async (msg) => {
    if (msg.job?.error) showError(msg.job.error);
    // A calibration replaces the one in use; no state message says so.
    if (isCalibrationJob(msg.job) && msg.job.result?.passed !== undefined) {
      try {
        const state = await getJSON('/api/state', { quiet: true });
        if (store.state) store.state.calibration = state.calibration;
        showCalibration(state.calibration);
      } catch {
        // only the footer's line is stale
      }
    }
  });
  on('connection', (c) => {
    if (c.events === false) {
      byId('connection').hidden = false;
      store.client = null;
      showControl();
    } else if (c.events === true) {
      byId('connection').hidden = true;
    }
  });

  live.init();
  calibrate.init();
  scan.init();
  sessions.init();
  camera.init();

  showPage();
  connectEvents();
  // For a person debugging in the console: who we are.
  window.triscanClient = getClientId;
}

init();
