// The one place the page's idea of the job changes: from /ws/events messages, from the
// state, and from the Job that a POST answers.  Each change is emitted as 'jobchange'.

import { emit } from './api.js';
import { store } from './store.js';

/**
 * Take a Job as the current one.  source: 'ws' (a job/finished message), 'state' (a full
 * state) or 'http' (a POST's answer, which may arrive after newer websocket news).
 */
export function applyJob(job, source) {
  const prev = store.job;
  // The server broadcasts every change of a job (started, paused, ..., done) on the
  // websocket, in order, while a POST's answer races with those messages.  So an answer
  // only counts for a job the websocket has not announced yet.
  if (job && prev && source === 'http' && job.id <= prev.id) return;
  const isNew = !!job && (!prev || prev.id !== job.id);
  store.job = job ? { ...job } : null;
  if (store.job) {
    delete store.job.type;
    // "ready" is the instant between starting a job and its first step: it runs.
    if (store.job.state === 'ready') store.job.state = 'running';
  }
  if (isNew && source === 'ws') emit('newjob', store.job);
  emit('jobchange', store.job);
}

/** Merge a progress (or step) message into the current job. */
export function applyProgress(msg) {
  if (!store.job) return;
  for (const key of ['done', 'total', 'elapsed_s', 'eta_s', 'phase', 'points']) {
    if (msg[key] !== undefined) store.job[key] = msg[key];
  }
  emit('jobchange', store.job);
}
