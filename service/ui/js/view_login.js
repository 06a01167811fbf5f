// Asking for the API key; it is checked with one request before the page goes on.

import { ApiError, forgetKey, getJson, setKey } from './api.js';
import { h, notice, replace } from './dom.js';

export function loginView(root, { message, onDone }) {
  const input = h('input', {
    id: 'api-key',
    type: 'password',
    autocomplete: 'off',
    spellcheck: 'false',
    required: true,
    placeholder: 'your API key',
  });
  const status = h('div', { class: 'login-status' }, message ? notice('error', message) : null);
  const form = h(
    'form',
    { class: 'login panel', id: 'login-form' },
    h('h1', {}, 'Enter your API key'),
    h('p', {}, 'The key is kept in this browser tab only and sent as the Authorization header.'),
    h('label', { for: 'api-key' }, 'API key'),
    input,
    h('button', { type: 'submit' }, 'Use this key'),
    status,
  );
  form.addEventListener('submit', async (event) => {
    event.preventDefault();
    const key = input.value.trim();
    if (!key) return;
    setKey(key);
    replace(status, notice('info', 'Checking the key…'));
    try {
      await getJson('/v1/jobs?limit=1');
      onDone();
    } catch (exc) {
      // A 401 re-renders this view with the API's words (the 'slam:unauthorized' event).
      if (!(exc instanceof ApiError) || exc.status !== 401) {
        forgetKey();
        replace(status, notice('error', `Could not check the key: ${exc.message}`));
      }
    }
  });
  root.append(form);
  input.focus();
  return () => {};
}
