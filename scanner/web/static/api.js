// Talking to the triscan server: JSON over HTTP, the /ws/events and /ws/camera websockets.
// Everything the page learns goes out on one small event bus, so each tab's module only
// listens for what it shows.

import { showError } from './ui.js';

// ---------------------------------------------------------------------------- event bus

const listeners = new Map();

/** Call fn(data) for every message of this type ('state', 'job', 'points', ...). */
export function on(type, fn) {
  if (!listeners.has(type)) listeners.set(type, []);
  listeners.get(type).push(fn);
}

export function emit(type, data) {
  for (const fn of listeners.get(type) || []) {
    try {
      fn(data);
    } catch (err) {
      // One broken view must not stop the others from updating; but say so.
      console.error(err);
      showError(`The page failed to show a "${type}" message: ${err.message}`);
    }
  }
}

// ------------------------------------------------------------------------------- client

// The client id from the hello message: every POST carries it (the control lock).
let clientId = null;
let clientReady;
let resolveClient;
resetClient();

function resetClient() {
  clientReady = new Promise((resolve) => { resolveClient = resolve; });
}

export function getClientId() {
  return clientId;
}

/** An error the server (or the network) answered; already shown in the banner. */
export class ApiError extends Error {
  constructor(message, status) {
    super(message);
    this.status = status;
  }
}

async function errorLine(resp) {
  // The server answers every error as {"error": "one line"}; anything else is worded here.
  let text = '';
  try {
    text = await resp.text();
    const body = JSON.parse(text);
    if (body && typeof body.error === 'string') return body.error;
  } catch {
    // not JSON: fall through
  }
  if (resp.status === 401) {
    return 'Not authorised: open the page with the address that "triscan ui" printed (it carries ?token=...).';
  }
  return `${resp.status} ${resp.statusText}${text ? ': ' + text.slice(0, 200) : ''}`;
}

async function request(method, path, body, { quiet = false } = {}) {
  const headers = { Accept: 'application/json' };
  let payload;
  if (method === 'POST') {
    // Wait (briefly) for the hello, since the lock is keyed by the client id.
    if (clientId === null) {
      await Promise.race([clientReady, new Promise((r) => setTimeout(r, 5000))]);
    }
    headers['Content-Type'] = 'application/json';
    if (clientId !== null) headers['X-Triscan-Client'] = String(clientId);
    payload = JSON.stringify(body ?? {});
  }
  let resp;
  try {
    resp = await fetch(path, { method, headers, body: payload, credentials: 'same-origin' });
  } catch (err) {
    const msg = `Cannot reach the scanner (${method} ${path}): ${err.message}`;
    if (!quiet) showError(msg);
    throw new ApiError(msg, 0);
  }
  if (!resp.ok) {
    const msg = await errorLine(resp);
    if (!quiet) showError(msg);
    throw new ApiError(msg, resp.status);
  }
  try {
    return await resp.json();
  } catch (err) {
    const msg = `The scanner's answer to ${method} ${path} is not JSON: ${err.message}`;
    if (!quiet) showError(msg);
    throw new ApiError(msg, resp.status);
  }
}

/** GET a JSON answer; errors are shown in the banner and thrown. */
export function getJSON(path, opts) {
  return request('GET', path, undefined, opts);
}

/** POST a JSON body with the client id; errors are shown in the banner and thrown. */
export function post(path, body = {}, opts) {
  return request('POST', path, body, opts);
}

// --------------------------------------------------------------------------- websockets

function wsUrl(path) {
  return `${location.protocol === 'https:' ? 'wss:' : 'ws:'}//${location.host}${path}`;
}

/**
 * A websocket that reconnects with backoff (0.5 s doubling to 8 s) whenever it closes:
 * a server restart or a dropped network must not need a page reload.
 */
class Reconnecting {
  constructor(path, { onOpen, onMessage, onClose }) {
    this.path = path;
    this.onOpen = onOpen;
    this.onMessage = onMessage;
    this.onClose = onClose;
    this.delay = 500;
    this.ws = null;
    this.connect();
  }

  connect() {
    const ws = new WebSocket(wsUrl(this.path));
    ws.binaryType = 'arraybuffer';
    this.ws = ws;
    ws.addEventListener('open', () => {
      this.delay = 500;
      this.onOpen?.(ws);
    });
    ws.addEventListener('message', (ev) => this.onMessage(ev.data, ws));
    ws.addEventListener('close', () => {
      if (this.ws !== ws) return;
      this.onClose?.();
      setTimeout(() => this.connect(), this.delay);
      this.delay = Math.min(this.delay * 2, 8000);
    });
    // 'error' is always followed by 'close'; nothing more to do here.
  }

  send(data) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(data);
  }
}

// ---- /ws/events

const LITTLE_ENDIAN = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;
const MAGIC = 0x31535450; // "PTS1" read as a little-endian uint32

/**
 * A binary point chunk: "PTS1", uint32 step, uint32 n, float32[3n] xyz, uint8[3n] rgb.
 * Returns {step, n, positions: Float32Array, colors: Uint8Array}.
 */
export function parsePoints(buf) {
  const dv = new DataView(buf);
  if (buf.byteLength < 12 || dv.getUint32(0, true) !== MAGIC) {
    throw new Error('a binary message that is not a PTS1 point chunk');
  }
  const step = dv.getUint32(4, true);
  const n = dv.getUint32(8, true);
  const need = 12 + 12 * n + 3 * n;
  if (buf.byteLength < need) throw new Error(`a point chunk cut short (${buf.byteLength} of ${need} bytes)`);
  let positions;
  if (LITTLE_ENDIAN) {
    positions = new Float32Array(buf, 12, 3 * n); // offset 12 is 4-byte aligned
  } else {
    positions = new Float32Array(3 * n);
    for (let i = 0; i < 3 * n; i++) positions[i] = dv.getFloat32(12 + 4 * i, true);
  }
  const colors = new Uint8Array(buf, 12 + 12 * n, 3 * n);
  return { step, n, positions, colors };
}

let connectedOnce = false;

/** Connect /ws/events: text messages are emitted by their type, point chunks as 'points'. */
export function connectEvents() {
  return new Reconnecting('/ws/events', {
    onOpen: () => emit('connection', { events: true }),
    onClose: () => {
      clientId = null;
      resetClient();
      emit('connection', { events: false });
    },
    onMessage: (data) => {
      if (typeof data !== 'string') {
        let chunk;
        try {
          chunk = parsePoints(data);
        } catch (err) {
          showError(`The scanner sent ${err.message}.`);
          return;
        }
        emit('points', chunk);
        return;
      }
      let msg;
      try {
        msg = JSON.parse(data);
      } catch {
        showError('The scanner sent a message that is not JSON.');
        return;
      }
      if (msg.type === 'hello') {
        clientId = msg.client;
        resolveClient(clientId);
        if (connectedOnce) emit('reconnected', msg);
        connectedOnce = true;
      }
      emit(msg.type, msg);
    },
  });
}

// ---- /ws/camera

const textDecoder = new TextDecoder();

/**
 * Connect /ws/camera.  onFrame(header, jpegBytes, first) returns a promise; "next" is sent
 * when it settles, so the server never queues frames for a slow page.  `first` is true for
 * the first frame of each connection.
 */
export function connectCamera(onFrame) {
  let pending = null; // a frame waiting while another one is being drawn
  let drawing = false;
  let sock = null;
  let first = true;

  async function drawLoop() {
    drawing = true;
    while (pending) {
      const { header, jpeg, isFirst } = pending;
      pending = null;
      try {
        await onFrame(header, jpeg, isFirst);
      } catch (err) {
        console.warn('camera frame not drawn:', err);
      }
      sock.send('next');
    }
    drawing = false;
  }

  sock = new Reconnecting('/ws/camera', {
    onOpen: () => {
      first = true;
      emit('connection', { camera: true });
    },
    onClose: () => {
      pending = null;
      emit('connection', { camera: false });
    },
    onMessage: (data) => {
      if (typeof data === 'string') return; // the camera socket only sends binary frames
      const dv = new DataView(data);
      const hlen = dv.getUint32(0, true);
      let header;
      try {
        header = JSON.parse(textDecoder.decode(new Uint8Array(data, 4, hlen)));
      } catch {
        sock.send('next');
        return;
      }
      const jpeg = new Uint8Array(data, 4 + hlen);
      // Only the newest frame matters: a frame still waiting is dropped (and acknowledged,
      // so the server sends the next one).
      if (pending) sock.send('next');
      pending = { header, jpeg, isFirst: first };
      first = false;
      if (!drawing) drawLoop();
    },
  });
  return sock;
}
