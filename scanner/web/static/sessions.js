// The Sessions tab: every scan session on disk, with its files, and resume/reconstruct.

import { getJSON, on, post } from './api.js';
import { applyJob } from './jobs.js';
import { store } from './store.js';
import { adoptControl, byId, el, formatDate, isActive, setEnabled } from './ui.js';

let loading = false;
let again = false;

function fileLink(cls, url, words, newTab) {
  if (!url) return null;
  const a = el('a', { className: cls, href: url, textContent: words });
  if (newTab) {
    a.target = '_blank';
    a.rel = 'noopener';
  } else {
    a.download = '';
  }
  return a;
}

function sessionRow(s) {
  const files = s.files || {};
  const links = el('td', { className: 'files' }, [
    fileLink('report', files.report, 'report', true),
    fileLink('cloud', files.cloud, 'cloud', false),
    fileLink('preview', files.preview, 'preview', true),
    fileLink('mesh', files.mesh, 'mesh', false),
  ]);
  const actions = el('td', { className: 'actions' });
  if (!s.complete) {
    const resume = adoptControl(el('button', { type: 'button', className: 'resume', textContent: 'Resume' }));
    resume.addEventListener('click', () => act(s.name, 'resume'));
    actions.append(resume);
  }
  const rebuild = adoptControl(el('button', { type: 'button', className: 'reconstruct', textContent: 'Reconstruct' }));
  rebuild.title = 'Compute the cloud (and mesh) again from the saved steps';
  rebuild.addEventListener('click', () => act(s.name, 'reconstruct'));
  actions.append(rebuild);

  let complete = s.complete ? 'yes' : 'no';
  if (s.running) complete = 'running now';
  return el('tr', { className: `session${s.complete ? ' complete' : ''}`, dataset: { name: s.name } }, [
    el('td', { className: 'name', textContent: s.name }),
    el('td', { textContent: s.mode ?? '' }),
    el('td', { textContent: `${s.steps_done ?? 0}/${s.steps_total ?? '?'}` }),
    el('td', { className: 'complete-cell', textContent: complete }),
    el('td', { textContent: formatDate(s.created) }),
    links,
    actions,
  ]);
}

function updateButtons() {
  const active = isActive(store.job);
  for (const row of byId('sessions-table').querySelectorAll('tr.session')) {
    const running = row.querySelector('.complete-cell')?.textContent === 'running now';
    for (const b of row.querySelectorAll('button')) setEnabled(b, !active && !running);
  }
}

async function act(name, what) {
  try {
    const job = await post(`/api/sessions/${encodeURIComponent(name)}/${what}`, {});
    applyJob(job, 'http');
    location.hash = '#scan'; // watch it there
  } catch {
    // the banner says why
  }
}

/** Fill the table from GET /api/sessions (one request at a time). */
export async function refresh() {
  if (loading) {
    again = true;
    return;
  }
  loading = true;
  const tbody = byId('sessions-table').tBodies[0];
  try {
    const answer = await getJSON('/api/sessions');
    const list = answer.sessions || [];
    if (!list.length) {
      tbody.replaceChildren(el('tr', { className: 'empty' }, [el('td', { colSpan: 7, textContent: 'No sessions yet: a scan makes one.' })]));
    } else {
      tbody.replaceChildren(...list.map(sessionRow));
    }
    updateButtons();
  } catch (err) {
    tbody.replaceChildren(el('tr', { className: 'empty' }, [el('td', { colSpan: 7, textContent: `Could not list the sessions: ${err.message}` })]));
  } finally {
    loading = false;
    if (again) {
      again = false;
      refresh();
    }
  }
}

// The list is read when it can be seen: on showing the tab, and while it is shown when a
// job starts or finishes.  (Reading it on every event would also leave requests in flight
// for nothing when the page reloads.)
function refreshSoon() {
  if (store.page === 'sessions') refresh();
}

export function init() {
  byId('sessions-refresh').addEventListener('click', refresh);
  on('state', (state) => {
    byId('sessions-dir').textContent = state.sessions_dir ? ` in ${state.sessions_dir}` : '';
    refreshSoon();
  });
  on('finished', refreshSoon);
  on('newjob', refreshSoon); // a new scan is a new session
  on('jobchange', updateButtons);
  on('page', (page) => { if (page === 'sessions') refresh(); });
}
