// Small helpers every tab uses: the error banner, the notes list, enabling controls
// (combined with the "watching" state), building elements and wording numbers.

// ------------------------------------------------------------------------ error banner

/** Show one line in the dismissable #error-banner (the latest error wins). */
export function showError(message) {
  const banner = document.getElementById('error-banner');
  const text = document.getElementById('error-text');
  if (!banner || !text) return;
  text.textContent = String(message);
  banner.hidden = false;
}

export function hideError() {
  const banner = document.getElementById('error-banner');
  if (banner) banner.hidden = true;
}

// ------------------------------------------------------------------------------- notes

/** Add a dismissable note (a job's warning) to #notes. */
export function addNote(message) {
  const list = document.getElementById('notes');
  if (!list) return;
  const button = el('button', { type: 'button', className: 'small', textContent: 'Dismiss' });
  const li = el('li', { className: 'note' }, [el('span', { textContent: message }), button]);
  button.addEventListener('click', () => li.remove());
  list.append(li);
  // Keep the list short: a long scan may warn often.
  while (list.children.length > 8) list.firstElementChild.remove();
}

// ------------------------------------------------------------------- enabled/watching

// Inputs with class "ctl" change the scanner: they are disabled while another tab holds
// the control lock, on top of whatever their own state says (a job running, ...).
let watching = false;
const ownOff = new WeakSet();

function refresh(elem) {
  elem.disabled = ownOff.has(elem) || (watching && elem.classList.contains('ctl'));
}

/** Enable or disable an element by its own rules; watching still disables .ctl ones. */
export function setEnabled(elem, enabled) {
  if (!elem) return;
  if (enabled) ownOff.delete(elem);
  else ownOff.add(elem);
  refresh(elem);
}

/** Mark a freshly built control element (class ctl) and apply the watching state. */
export function adoptControl(elem, enabled = true) {
  elem.classList.add('ctl');
  setEnabled(elem, enabled);
  return elem;
}

export function setWatching(value) {
  watching = value;
  document.body.classList.toggle('watching', value);
  for (const elem of document.querySelectorAll('.ctl')) refresh(elem);
}

export function isWatching() {
  return watching;
}

// ------------------------------------------------------------------------- elements

/** document.createElement with properties (and dataset via {dataset: {...}}) and children. */
export function el(tag, props = {}, children = []) {
  const elem = document.createElement(tag);
  for (const [key, value] of Object.entries(props)) {
    if (key === 'dataset') Object.assign(elem.dataset, value);
    else if (key === 'attrs') for (const [a, v] of Object.entries(value)) elem.setAttribute(a, v);
    else elem[key] = value;
  }
  for (const child of [].concat(children)) {
    if (child !== null && child !== undefined) elem.append(child);
  }
  return elem;
}

export function byId(id) {
  return document.getElementById(id);
}

/** Set textContent only when it changes (cheap to call on every camera frame). */
export function setText(elem, text) {
  if (elem && elem.textContent !== text) elem.textContent = text;
}

// ------------------------------------------------------------------------- wording

/** Seconds in words: "8 s", "2 min 5 s", "1 h 3 min". */
export function formatSeconds(s) {
  if (s === null || s === undefined || !Number.isFinite(s)) return '';
  s = Math.max(0, Math.round(s));
  if (s < 60) return `${s} s`;
  const m = Math.floor(s / 60);
  if (m < 60) return `${m} min ${s % 60} s`;
  return `${Math.floor(m / 60)} h ${m % 60} min`;
}

/** A number with at most `digits` decimals, trailing zeros dropped. */
export function formatNumber(v, digits = 3) {
  if (v === null || v === undefined || !Number.isFinite(Number(v))) return '—';
  return String(Number(Number(v).toFixed(digits)));
}

/** A server time (ISO text or seconds since the epoch) in the local calendar. */
export function formatDate(value) {
  if (value === null || value === undefined || value === '') return '—';
  let date;
  if (typeof value === 'number') date = new Date(value < 1e12 ? value * 1000 : value);
  else date = new Date(value);
  if (Number.isNaN(date.getTime())) return String(value);
  return date.toLocaleString();
}

/** The file name part of a URL, for a download attribute. */
export function baseName(url) {
  try {
    const path = new URL(url, location.href).pathname;
    return decodeURIComponent(path.slice(path.lastIndexOf('/') + 1)) || 'download';
  } catch {
    return 'download';
  }
}

/** fn debounced: called once, `ms` after the last call, with the last arguments. */
export function debounce(fn, ms) {
  let timer = null;
  return (...args) => {
    clearTimeout(timer);
    timer = setTimeout(() => fn(...args), ms);
  };
}

/** Scan-like jobs make points; calibrations do not. */
export function isScanJob(job) {
  return !!job && ['scan', 'resume', 'reconstruct'].includes(job.kind);
}

export function isCalibrationJob(job) {
  return !!job && ['calibration', 'projector-calibration'].includes(job.kind);
}

export function isActive(job) {
  return !!job && job.state !== 'done';
}
