// The page's router: #/login, #/jobs, #/jobs/<id>, #/datasets, #/new[/<dataset>][?from=<job>].
// Each view renders into <main> and returns a function that stops what it started
// (polling, event streams, the map).

import { forgetKey, getKey } from './api.js';
import { datasetsView } from './view_datasets.js';
import { jobView } from './view_job.js';
import { jobsView } from './view_jobs.js';
import { loginView } from './view_login.js';
import { newJobView } from './view_new_job.js';

const main = document.getElementById('view');
const nav = document.getElementById('nav');
let cleanup = () => {};
let returnTo = '#/jobs';

function parseRoute() {
  const hash = window.location.hash.replace(/^#/, '') || '/jobs';
  const [path, query = ''] = hash.split('?');
  const parts = path.split('/').filter(Boolean).map(decodeURIComponent);
  return { parts, query: new URLSearchParams(query) };
}

function render(message = null) {
  cleanup();
  cleanup = () => {};
  main.replaceChildren();
  const { parts, query } = parseRoute();
  if (!getKey() || parts[0] === 'login') {
    if (parts[0] !== 'login') returnTo = window.location.hash || '#/jobs';
    nav.hidden = true;
    cleanup = loginView(main, { message, onDone: () => navigate(returnTo) });
    return;
  }
  nav.hidden = false;
  for (const link of nav.querySelectorAll('[data-nav]')) {
    link.classList.toggle('active', link.dataset.nav === (parts[0] || 'jobs'));
  }
  if (parts[0] === 'jobs' && parts[1]) cleanup = jobView(main, parts[1]);
  else if (parts[0] === 'datasets') cleanup = datasetsView(main);
  else if (parts[0] === 'new') cleanup = newJobView(main, parts[1] || null, query.get('from'));
  else cleanup = jobsView(main);
}

function navigate(hash) {
  if (window.location.hash === hash) render();
  else window.location.hash = hash;
}

window.addEventListener('hashchange', () => render());
window.addEventListener('slam:unauthorized', (event) => {
  returnTo = window.location.hash.startsWith('#/login') ? returnTo : window.location.hash || '#/jobs';
  render(`The service refused the key (${event.detail}). Enter a valid API key.`);
});
document.getElementById('sign-out').addEventListener('click', () => {
  forgetKey();
  returnTo = '#/jobs';
  render('The key was forgotten in this tab.');
});
render();
