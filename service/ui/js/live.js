// Following a job as it runs: the server-sent events of GET /v1/jobs/{id}/events, read with
// fetch (EventSource cannot send an Authorization header). If the API has no events
// endpoint, polling with backoff takes over. Network failures back off and retry.

import { ApiError, errorOf, getJson, jobPath, request } from './api.js';
import { sleep } from './dom.js';

export const TERMINAL = new Set(['succeeded', 'failed', 'canceled']);

const backoff = (failures) => Math.min(30_000, 1000 * 2 ** Math.max(0, failures - 1));

// Calls onEvent(type, data) per event; resolves true when the server ended the stream
// with 'end', false when the connection closed without one.
async function readEvents(response, onEvent) {
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = '';
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return false;
    buffer += value;
    let cut;
    while ((cut = buffer.indexOf('\n\n')) >= 0) {
      const block = buffer.slice(0, cut);
      buffer = buffer.slice(cut + 2);
      let type = 'message';
      const data = [];
      for (const raw of block.split('\n')) {
        const line = raw.replace(/\r$/, '');
        if (line.startsWith(':')) continue; // keep-alive comment
        const colon = line.indexOf(':');
        const field = colon < 0 ? line : line.slice(0, colon);
        const text = colon < 0 ? '' : line.slice(colon + 1).replace(/^ /, '');
        if (field === 'event') type = text;
        else if (field === 'data') data.push(text);
      }
      if (!data.length) continue;
      const payload = JSON.parse(data.join('\n'));
      if (type === 'error') throw new ApiError(503, payload.detail || 'stream error');
      onEvent(type, payload);
      if (type === 'end') return true;
    }
  }
}

// Follow a job; returns a function that stops following.
// onJob(record) on every change; onProblem(error) on a failure (null once it recovers).
export function followJob(jobId, { onJob, onProblem = () => {} }) {
  const control = new AbortController();
  const { signal } = control;

  async function viaEvents() {
    let failures = 0;
    while (!signal.aborted) {
      try {
        const response = await request(`${jobPath(jobId)}/events`, {
          headers: { Accept: 'text/event-stream' },
          signal,
        });
        if (response.status === 404 || response.status === 405) return 'poll';
        if (!response.ok) throw await errorOf(response);
        onProblem(null);
        failures = 0;
        const ended = await readEvents(response, (type, data) => {
          if (type === 'job') onJob(data);
        });
        if (ended) return 'done';
      } catch (exc) {
        if (signal.aborted) return 'done';
        if (exc instanceof ApiError && exc.status === 401) return 'done';
        failures += 1;
        onProblem(exc);
      }
      await sleep(backoff(failures), signal);
    }
    return 'done';
  }

  // Polling: 1 s while the job changes, slower (up to 15 s) while it does not.
  async function viaPolling() {
    let delay = 1000;
    let lastStamp = null;
    let failures = 0;
    while (!signal.aborted) {
      try {
        const job = await getJson(jobPath(jobId), { signal });
        onProblem(null);
        failures = 0;
        if (job.updated_at !== lastStamp) {
          lastStamp = job.updated_at;
          delay = 1000;
          onJob(job);
        } else {
          delay = Math.min(15_000, delay * 1.5);
        }
        if (TERMINAL.has(job.state)) return;
      } catch (exc) {
        if (signal.aborted) return;
        onProblem(exc);
        if (exc instanceof ApiError && (exc.status === 404 || exc.status === 401)) return;
        failures += 1;
        delay = backoff(failures);
      }
      await sleep(delay, signal);
    }
  }

  (async () => {
    if ((await viaEvents()) === 'poll') await viaPolling();
  })();
  return () => control.abort();
}

// Run fetchOnce() repeatedly: every minMs while it reports activity (returns true),
// backing off to maxMs while nothing is going on, and after errors.
export function pollWithBackoff(fetchOnce, { minMs = 2000, maxMs = 30_000 } = {}) {
  const control = new AbortController();
  (async () => {
    let delay = minMs;
    while (!control.signal.aborted) {
      let active = false;
      try {
        active = await fetchOnce(control.signal);
      } catch (exc) {
        if (control.signal.aborted) return;
        if (exc instanceof ApiError && exc.status === 401) return;
      }
      delay = active ? minMs : Math.min(maxMs, delay * 2);
      await sleep(delay, control.signal);
    }
  })();
  return () => control.abort();
}
