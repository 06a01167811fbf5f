// The one way the page talks to the service: the public /v1 API, the key only in the
// Authorization header. The key lives in this tab's sessionStorage and nowhere else: never
// in a URL, a cookie or the console.

const KEY_ITEM = 'slam.apiKey';

export function getKey() {
  return sessionStorage.getItem(KEY_ITEM);
}

export function setKey(key) {
  sessionStorage.setItem(KEY_ITEM, key);
}

export function forgetKey() {
  sessionStorage.removeItem(KEY_ITEM);
}

export class ApiError extends Error {
  constructor(status, message, body = null) {
    super(message);
    this.name = 'ApiError';
    this.status = status;
    this.body = body;
  }
}

// The API's own words: a string detail as it is; a validation list as "field: reason".
export function describeError(status, body) {
  const detail = body && body.detail;
  if (typeof detail === 'string') return detail;
  if (Array.isArray(detail)) {
    return detail
      .map((d) => {
        const where = (d.loc || []).filter((part) => part !== 'body').join('.');
        return where ? `${where}: ${d.msg}` : d.msg;
      })
      .join('; ');
  }
  return status ? `the service answered HTTP ${status}` : 'the service did not answer';
}

// A 401 means the key is wrong (or was revoked): forget it and let the page ask again.
export function reportUnauthorized(message) {
  forgetKey();
  window.dispatchEvent(new CustomEvent('slam:unauthorized', { detail: message }));
}

export function authHeaders(extra = {}) {
  const headers = new Headers(extra);
  const key = getKey();
  if (key) headers.set('Authorization', `Bearer ${key}`);
  return headers;
}

export async function errorOf(response) {
  let body = null;
  try {
    body = await response.json();
  } catch {
    body = null;
  }
  const error = new ApiError(response.status, describeError(response.status, body), body);
  if (response.status === 401) reportUnauthorized(error.message);
  return error;
}

// fetch with the key; network failures become an ApiError with status 0.
export async function request(path, { method = 'GET', headers = {}, body, signal } = {}) {
  try {
    return await fetch(path, {
      method,
      headers: authHeaders(headers),
      body,
      signal,
      cache: 'no-store',
      credentials: 'omit',
      referrerPolicy: 'no-referrer',
    });
  } catch (exc) {
    if (exc.name === 'AbortError') throw exc;
    throw new ApiError(0, 'the service is unreachable: check the connection, then retry');
  }
}

export async function getJson(path, options = {}) {
  const response = await request(path, options);
  if (!response.ok) throw await errorOf(response);
  return response.status === 204 ? null : response.json();
}

export async function sendJson(path, method, value) {
  return getJson(path, {
    method,
    headers: { 'Content-Type': 'application/json' },
    body: value === undefined ? undefined : JSON.stringify(value),
  });
}

export async function getBlob(path, options = {}) {
  const response = await request(path, options);
  if (!response.ok) throw await errorOf(response);
  return response.blob();
}

// Whether an optional endpoint exists here (feature detection): 404 means no. A 405 on
// HEAD means the route exists but answers GET only.
export async function exists(path) {
  try {
    const response = await request(path, { method: 'HEAD' });
    return response.ok || response.status === 405;
  } catch {
    return false;
  }
}

export const jobPath = (id) => `/v1/jobs/${encodeURIComponent(id)}`;
export const datasetPath = (id) => `/v1/datasets/${encodeURIComponent(id)}`;
export const artifactPath = (jobId, name) =>
  `${jobPath(jobId)}/artifacts/${encodeURIComponent(name)}`;

// Save a file fetched with the key: a blob URL the browser downloads, then releases.
export async function download(path, name) {
  const blob = await getBlob(path);
  const url = URL.createObjectURL(blob);
  const link = document.createElement('a');
  link.href = url;
  link.download = name;
  document.body.append(link);
  link.click();
  link.remove();
  setTimeout(() => URL.revokeObjectURL(url), 60_000);
}
