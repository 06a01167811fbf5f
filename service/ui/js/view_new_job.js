// Starting a job: choose the dataset, set parameters in the form generated from the API's
// schema, see the effective parameters and the request body, submit.

import { datasetPath, getJson, jobPath, sendJson } from './api.js';
import { h, notice, replace } from './dom.js';
import { applyValues, buildParamForm, loadJobSchema } from './paramform.js';
import { factsTable } from './view_datasets.js';

export function newJobView(root, datasetId, fromJob) {
  const select = h('select', { id: 'job-dataset', required: true });
  const facts = h('div', { id: 'job-dataset-facts' });
  const formBox = h('div', { id: 'param-form' });
  const effective = h('pre', { id: 'effective-params', class: 'code' });
  const profileNote = h('p', { class: 'muted', id: 'profile-note' });
  const body = h('pre', { id: 'request-body', class: 'code' });
  const status = h('div', { id: 'job-status' });
  const submit = h('button', { type: 'submit', id: 'job-submit' }, 'Start the job');
  const form = h(
    'form',
    { class: 'panel', id: 'job-form', novalidate: true },
    h('h1', {}, 'New job'),
    h('label', { for: 'job-dataset' }, 'Dataset'),
    select,
    facts,
    h('h2', {}, 'Parameters'),
    h('p', { class: 'muted' }, 'Defaults, bounds and descriptions come from the API (RunParams). Only what you change is sent.'),
    formBox,
    h('div', { class: 'columns' },
      h('div', {}, h('h3', {}, 'Effective parameters'), profileNote, effective),
      h('div', {}, h('h3', {}, 'Request body (POST /v1/jobs)'), body),
    ),
    submit,
    status,
  );
  root.append(form);
  let paramForm = null;
  const datasets = new Map();

  // A run profile (RunParams.profile) sets the fields not sent. The dataset's facts say
  // which one 'auto' picks for it, why, and what it sets (chosen at ingest).
  function applyProfile(params, all) {
    if (!('profile' in all)) return 'Defaults and your changes.';
    const chosen = datasets.get(select.value)?.facts?.profile;
    const auto = all.profile === 'auto';
    const wanted = auto ? chosen?.name : all.profile;
    if (!chosen || wanted !== chosen.name) {
      return `Defaults and your changes. Profile '${all.profile}' sets its values on the fields ` +
        'you did not set when the job starts (not shown here); the results say what it set.';
    }
    const set = Object.entries(chosen.applied || {}).filter(([name]) => !(name in params));
    for (const [name, value] of set) all[name] = value;
    all.profile = chosen.name;
    const what = set.length ? set.map(([k, v]) => `${k} = ${JSON.stringify(v)}`).join(', ') : 'nothing over the defaults';
    return `Profile '${chosen.name}'${auto ? ", picked by 'auto' for this dataset" : ''} ` +
      `(${(chosen.reasons || []).join('; ')}) sets ${what}; with your changes and the defaults:`;
  }

  function update() {
    if (!paramForm) return null;
    const { params, effective: all, top, errors } = paramForm.read();
    const request = { dataset_id: select.value, params, ...top };
    profileNote.textContent = applyProfile(params, all);
    effective.textContent = JSON.stringify(all, null, 2);
    body.textContent = JSON.stringify(request, null, 2);
    submit.disabled = errors.length > 0 || !select.value;
    return { request, errors };
  }

  function showFacts() {
    const dataset = datasets.get(select.value);
    replace(facts, dataset ? factsTable(dataset) : null);
    update();
  }

  (async () => {
    try {
      const [page, schema, source] = await Promise.all([
        getJson('/v1/datasets?limit=1000'),
        loadJobSchema(),
        fromJob ? getJson(jobPath(fromJob)) : Promise.resolve(null),
      ]);
      for (const d of page.data) datasets.set(d.id, d);
      if (datasetId && !datasets.has(datasetId)) {
        // Not this key's (or deleted): say so, and show nothing of it.
        await getJson(datasetPath(datasetId));
      }
      replace(select, page.data.map((d) => h('option', { value: d.id }, `${d.name} (${d.id}, ${d.facts.scans} scans)`)));
      if (!page.data.length) replace(status, notice('info', 'Upload a dataset first (Datasets and upload).'));
      if (datasetId) select.value = datasetId;
      else if (source) select.value = source.dataset_id;
      paramForm = buildParamForm(formBox, schema);
      if (source) applyValues(paramForm, source.params);
      showFacts();
    } catch (exc) {
      // Nothing of the form, only the API's refusal (e.g. another key's dataset).
      replace(form, h('h1', {}, 'New job'), status);
      replace(status, notice('error', exc.message));
    }
  })();

  form.addEventListener('input', update);
  form.addEventListener('change', update);
  select.addEventListener('change', showFacts);
  form.addEventListener('submit', async (event) => {
    event.preventDefault();
    const state = update();
    if (!state) return;
    if (state.errors.length) {
      replace(status, notice('error', `Fix these first: ${state.errors.join('; ')}`));
      return;
    }
    submit.disabled = true;
    replace(status, notice('info', 'Submitting…'));
    try {
      const job = await sendJson('/v1/jobs', 'POST', state.request);
      window.location.hash = `#/jobs/${encodeURIComponent(job.id)}`;
    } catch (exc) {
      replace(status, notice('error', `The service refused the job: ${exc.message}`));
      submit.disabled = false;
    }
  });
  return () => {};
}
