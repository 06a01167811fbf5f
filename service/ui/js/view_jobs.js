// The jobs of this key, refreshed with backoff: every 2 s while one is active, slowing
// to 30 s while none is.

import { getJson } from './api.js';
import { formatSeconds, formatTime, h, notice, replace } from './dom.js';
import { pollWithBackoff, TERMINAL } from './live.js';

export function progressBar(job) {
  const pct = Number(job.progress || 0);
  return h(
    'div',
    { class: 'progress-cell' },
    h('progress', { max: '100', value: String(pct) }),
    h('span', { class: 'pct', 'data-progress': job.id }, `${pct.toFixed(1)} %`),
  );
}

export function stateBadge(state) {
  return h('span', { class: `badge state-${state}`, 'data-state': state }, state);
}

function row(job, names) {
  return h(
    'tr',
    { 'data-job': job.id },
    h('td', {}, h('a', { href: `#/jobs/${encodeURIComponent(job.id)}` }, job.id)),
    h('td', { title: job.dataset_id }, names.get(job.dataset_id) || job.dataset_id),
    h('td', {}, stateBadge(job.state)),
    h('td', {}, job.stage || '–'),
    h('td', {}, progressBar(job)),
    h('td', {}, TERMINAL.has(job.state) ? '–' : formatSeconds(job.eta_s)),
    h('td', {}, formatTime(job.created_at)),
  );
}

export function jobsView(root) {
  const body = h('tbody');
  const status = h('div');
  root.append(
    h(
      'section',
      { class: 'panel' },
      h('h1', {}, 'Jobs'),
      status,
      h(
        'table',
        { class: 'table', id: 'jobs-table' },
        h('thead', {}, h('tr', {}, ['Job', 'Dataset', 'State', 'Stage', 'Progress', 'ETA', 'Created'].map((t) => h('th', {}, t)))),
        body,
      ),
    ),
  );
  const names = new Map(); // dataset id -> name, fetched again when a job names a new one
  return pollWithBackoff(async (signal) => {
    try {
      const list = await getJson('/v1/jobs?limit=200', { signal });
      if (list.data.some((job) => !names.has(job.dataset_id))) {
        const datasets = await getJson('/v1/datasets?limit=1000', { signal });
        for (const d of datasets.data) names.set(d.id, d.name);
        for (const job of list.data) if (!names.has(job.dataset_id)) names.set(job.dataset_id, job.dataset_id);
      }
      replace(body, list.data.map((job) => row(job, names)));
      replace(
        status,
        list.data.length
          ? h('p', { class: 'muted' }, `${list.count} job(s) of this key.`)
          : notice('info', 'No jobs yet for this key: upload a dataset, then start a job on it.'),
      );
      return list.data.some((job) => !TERMINAL.has(job.state));
    } catch (exc) {
      if (exc.name !== 'AbortError') replace(status, notice('error', exc.message));
      throw exc;
    }
  });
}
