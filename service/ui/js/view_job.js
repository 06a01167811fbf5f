// One job: state, stage, progress and ETA as they change (server-sent events, or polling),
// the live preview after every chunk, cancel and delete, the log when the API has one,
// its parameters, and once it succeeded the results.

import { ApiError, getBlob, getJson, jobPath, sendJson } from './api.js';
import { formatSeconds, formatTime, h, notice, replace } from './dom.js';
import { followJob, TERMINAL } from './live.js';
import { showResults } from './results.js';
import { progressBar, stateBadge } from './view_jobs.js';

const ACTIVE = new Set(['queued', 'running']);

function summary(job) {
  const scans = job.scans_total ? `${job.scans_done} / ${job.scans_total}` : `${job.scans_done}`;
  const chunks = job.chunks_total ? `${job.chunks_done} / ${job.chunks_total}` : `${job.chunks_done}`;
  const rows = [
    ['state', stateBadge(job.state)],
    ['stage', job.stage ? `${job.stage} (stages: ${job.stages.join(' → ')})` : `– (stages: ${job.stages.join(' → ')})`],
    ['progress', progressBar(job)],
    ['scans', scans],
    ['chunks', chunks],
    ['time left', ACTIVE.has(job.state) ? formatSeconds(job.eta_s) : '–'],
    ['dataset', job.dataset_id],
    ['created', formatTime(job.created_at)],
    ['started', formatTime(job.started_at)],
    ['finished', formatTime(job.finished_at)],
  ];
  return h(
    'div',
    {},
    h('table', { class: 'facts', id: 'job-facts' }, h('tbody', {}, rows.map(([k, v]) => h('tr', {}, h('th', {}, k), h('td', {}, v))))),
    job.cancel_requested && ACTIVE.has(job.state) ? notice('info', 'Cancel requested: the job stops after its current chunk.') : null,
    job.error ? notice('error', `The job failed: ${job.error}`) : null,
  );
}

function logLine(entry) {
  if (typeof entry === 'string') return entry;
  if (entry && typeof entry === 'object') {
    const { time, ts, at, level, message, msg, event, ...rest } = entry;
    const head = [time || ts || at, level, message || msg || event].filter(Boolean).join(' ');
    const tail = Object.entries(rest).map(([k, v]) => `${k}=${typeof v === 'object' ? JSON.stringify(v) : v}`).join(' ');
    return [head, tail].filter(Boolean).join('  ');
  }
  return String(entry);
}

export function jobView(root, jobId) {
  let stopFollowing = () => {};
  let destroyResults = () => {};
  let previewUrl = null;
  let previewKey = null;
  let logEnabled = null;
  let lastLog = 0;
  let resultsShown = false;
  let closed = false;
  const status = h('div', { id: 'job-summary' }, notice('info', 'Loading…'));
  const problem = h('div', { id: 'job-problem' });
  const cancel = h('button', { type: 'button', id: 'job-cancel', class: 'danger' }, 'Cancel');
  const remove = h('button', { type: 'button', id: 'job-delete', class: 'danger' }, 'Delete');
  const again = h('a', { class: 'button', id: 'job-again' }, 'Run again with these parameters');
  const actions = h('div', { class: 'actions' }, cancel, remove, again);
  const previewImg = h('img', { id: 'preview-image', alt: 'the map so far' });
  const preview = h('figure', { id: 'live-preview', class: 'preview', hidden: true }, previewImg, h('figcaption', {}, 'The map so far, refreshed after every chunk.'));
  const logText = h('pre', { class: 'code log', id: 'job-log-text' });
  const logPanel = h('section', { class: 'panel', id: 'job-log', hidden: true }, h('h2', {}, 'Log'), logText);
  const params = h('pre', { class: 'code', id: 'job-params' });
  const results = h('section', { id: 'results', hidden: true });
  root.append(
    h(
      'section',
      { class: 'panel' },
      h('h1', {}, 'Job ', h('code', {}, jobId)),
      status,
      problem,
      actions,
      preview,
    ),
    results,
    logPanel,
    h('details', { class: 'panel' }, h('summary', {}, 'Parameters of this job'), params),
  );

  async function refreshPreview(job) {
    const key = `${job.stage}:${job.chunks_done}:${job.state}`;
    if (key === previewKey || job.state === 'succeeded' || job.state === 'queued') return;
    previewKey = key;
    try {
      const blob = await getBlob(`${jobPath(jobId)}/preview`);
      if (closed) return;
      if (previewUrl) URL.revokeObjectURL(previewUrl);
      previewUrl = URL.createObjectURL(blob);
      previewImg.src = previewUrl;
      preview.hidden = false;
    } catch {
      // no chunk has finished yet
    }
  }

  async function refreshLog(force = false) {
    if (logEnabled === false || (!force && Date.now() - lastLog < 3000)) return;
    lastLog = Date.now();
    try {
      const body = await getJson(`${jobPath(jobId)}/log?limit=1000`);
      const entries = Array.isArray(body) ? body : body?.data || body?.entries || body?.lines || [];
      const more = Number(body?.count) > entries.length ? `\n… the first ${entries.length} of ${body.count}` : '';
      logEnabled = true;
      logPanel.hidden = false;
      logText.textContent = entries.length ? entries.map(logLine).join('\n') + more : '(empty)';
    } catch (exc) {
      // No log endpoint in this API version: the panel stays hidden.
      if (exc instanceof ApiError && exc.status === 404) logEnabled = false;
    }
  }

  async function show(job) {
    if (closed) return;
    replace(status, summary(job));
    params.textContent = Object.keys(job.params || {}).length
      ? JSON.stringify(job.params, null, 2)
      : '{}  (all defaults)';
    again.href = `#/new/${encodeURIComponent(job.dataset_id)}?from=${encodeURIComponent(job.id)}`;
    cancel.disabled = !ACTIVE.has(job.state);
    remove.disabled = ACTIVE.has(job.state);
    refreshPreview(job);
    refreshLog(TERMINAL.has(job.state));
    if (job.state === 'succeeded' && !resultsShown) {
      resultsShown = true;
      preview.hidden = true;
      results.hidden = false;
      try {
        destroyResults = await showResults(results, job);
      } catch (exc) {
        results.append(notice('error', `Could not show the results: ${exc.message}`));
      }
    }
  }

  cancel.addEventListener('click', async () => {
    cancel.disabled = true;
    try {
      show(await sendJson(`${jobPath(jobId)}/cancel`, 'POST'));
    } catch (exc) {
      replace(problem, notice('error', exc.message));
    }
  });
  remove.addEventListener('click', async () => {
    if (remove.dataset.armed !== 'yes') {
      remove.dataset.armed = 'yes';
      remove.textContent = 'Click again to delete the job and its files';
      return;
    }
    try {
      await sendJson(jobPath(jobId), 'DELETE');
      window.location.hash = '#/jobs';
    } catch (exc) {
      replace(problem, notice('error', exc.message));
    }
  });

  (async () => {
    try {
      await show(await getJson(jobPath(jobId)));
    } catch (exc) {
      replace(status, notice('error', exc.message));
      actions.hidden = true;
      return;
    }
    if (closed) return;
    stopFollowing = followJob(jobId, {
      onJob: show,
      onProblem: (exc) => replace(problem, exc ? notice('error', `Following the job: ${exc.message}; retrying`) : null),
    });
  })();

  return () => {
    closed = true;
    stopFollowing();
    destroyResults();
    if (previewUrl) URL.revokeObjectURL(previewUrl);
  };
}
