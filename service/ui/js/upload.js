// Resumable upload of an archive or a CARMEN log: POST /v1/datasets/uploads, then the parts
// with PUT .../parts?offset=N, then POST .../commit. After a dropped connection the page
// asks the server how much arrived (GET .../uploads/{id}) and goes on from there; the
// upload id is kept in sessionStorage, so reloading the tab and choosing the same file
// resumes too.

import { ApiError, authHeaders, describeError, getJson, reportUnauthorized, sendJson } from './api.js';
import { sleep } from './dom.js';

const MAX_PART = 8 << 20; // bytes per part (the server's max_part_bytes may be lower)
const MAX_RETRIES = 8;
const HASH_LIMIT = 256 << 20; // hash in the browser only what fits comfortably in memory

const uploadsPath = '/v1/datasets/uploads';
const resumeItem = (file) => `slam.upload:${file.name}:${file.size}:${file.lastModified}`;

const retryable = (exc) => !exc.status || exc.status === 409 || exc.status === 429 || exc.status >= 500;

async function sha256Hex(file) {
  if (!globalThis.crypto?.subtle || file.size > HASH_LIMIT) return null;
  const digest = await crypto.subtle.digest('SHA-256', await file.arrayBuffer());
  return Array.from(new Uint8Array(digest), (b) => b.toString(16).padStart(2, '0')).join('');
}

// XMLHttpRequest, because fetch reports no upload progress.
function putPart(uploadId, offset, blob, onSent) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open('PUT', `${uploadsPath}/${encodeURIComponent(uploadId)}/parts?offset=${offset}`);
    for (const [name, value] of authHeaders({ 'Content-Type': 'application/octet-stream' })) {
      xhr.setRequestHeader(name, value);
    }
    xhr.upload.onprogress = (event) => onSent(event.loaded);
    xhr.onload = () => {
      let body = null;
      try {
        body = JSON.parse(xhr.responseText);
      } catch {
        body = null;
      }
      if (xhr.status >= 200 && xhr.status < 300) return resolve(body);
      const message = describeError(xhr.status, body);
      if (xhr.status === 401) reportUnauthorized(message);
      return reject(new ApiError(xhr.status, message, body));
    };
    xhr.onerror = () => reject(new ApiError(0, 'connection lost'));
    xhr.send(blob);
  });
}

async function startOrResume(file, name) {
  const saved = sessionStorage.getItem(resumeItem(file));
  if (saved) {
    try {
      const upload = await getJson(`${uploadsPath}/${encodeURIComponent(saved)}`);
      if (upload.size === file.size) return upload;
    } catch {
      // expired or committed: start again
    }
  }
  const sha256 = await sha256Hex(file);
  const upload = await sendJson(uploadsPath, 'POST', { name, size: file.size, sha256 });
  sessionStorage.setItem(resumeItem(file), upload.id);
  return upload;
}

// Upload ``file``; onProgress(bytesDone, total, note) as it goes; resolves to the dataset.
export async function uploadDataset(file, name, onProgress) {
  onProgress(0, file.size, 'starting');
  const upload = await startOrResume(file, name);
  const partBytes = Math.min(upload.max_part_bytes, MAX_PART);
  let offset = upload.offset;
  let failures = 0;
  let askOffset = false;
  while (offset < file.size) {
    try {
      if (askOffset) {
        offset = (await getJson(`${uploadsPath}/${encodeURIComponent(upload.id)}`)).offset;
        askOffset = false;
        if (offset >= file.size) break;
      }
      const end = Math.min(file.size, offset + partBytes);
      const start = offset;
      const answer = await putPart(upload.id, start, file.slice(start, end), (sent) =>
        onProgress(start + sent, file.size, failures ? `resumed at ${start} bytes` : ''),
      );
      offset = answer.offset;
      failures = 0;
    } catch (exc) {
      // A refusal (bad size, wrong key) is final; a lost connection, a conflicting offset
      // (409) or a busy server (429, 5xx) is resumed from what the server has.
      if (!retryable(exc)) throw exc;
      failures += 1;
      if (failures > MAX_RETRIES) {
        throw new ApiError(exc.status, `upload stopped after ${MAX_RETRIES} retries: ${exc.message}`);
      }
      onProgress(offset, file.size, `connection lost (${exc.message}); resuming, try ${failures}`);
      await sleep(Math.min(30_000, 500 * 2 ** failures));
      askOffset = true;
    }
  }
  // Committing again is idempotent (the same dataset), so a lost answer or a busy server
  // is retried; a refusal (e.g. 422, an invalid dataset) ends the upload on both sides.
  for (let attempt = 1; ; attempt += 1) {
    onProgress(file.size, file.size, 'received; the server is checking and unpacking it');
    try {
      const path = `${uploadsPath}/${encodeURIComponent(upload.id)}/commit`;
      const dataset = await sendJson(path, 'POST');
      sessionStorage.removeItem(resumeItem(file));
      return dataset;
    } catch (exc) {
      if (!retryable(exc) || exc.status === 409 || attempt > MAX_RETRIES) {
        if (exc.status >= 400 && exc.status < 500) sessionStorage.removeItem(resumeItem(file));
        throw exc;
      }
      onProgress(file.size, file.size, `${exc.message}; trying again (${attempt})`);
      await sleep(Math.min(30_000, 1000 * 2 ** attempt));
    }
  }
}
