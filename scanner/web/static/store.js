// What the page knows about the scanner, kept up to date by app.js from the /ws/events
// messages; the tab modules read it when they draw.

export const store = {
  client: null, // our client id (hello)
  state: null, // the last full State
  rig: null, // state.rig
  live: null, // Live: lasers on, overlays, line settings, board, table angle
  job: null, // the running or last Job (progress messages merged in)
  holder: null, // who holds the control lock
  page: 'live', // the tab shown
};

/** True when this tab holds the control lock. */
export function inControl() {
  return store.client !== null && store.holder !== null && String(store.holder) === String(store.client);
}

/** The colour of a laser by name, from the rig (grey when unknown). */
export function laserColor(name) {
  const laser = (store.rig?.lasers || []).find((l) => l.name === name);
  return laser?.color || '#888888';
}
