// Upload (resumable, with a progress bar) and the datasets of this key with their facts.

import { datasetPath, getJson, sendJson } from './api.js';
import { formatBytes, formatSeconds, formatTime, h, notice, replace } from './dom.js';
import { uploadDataset } from './upload.js';

export function factsTable(dataset) {
  const f = dataset.facts;
  const rows = [
    ['format', dataset.format],
    ['scans', `${f.scans} × ${f.beams} beams at ${f.lidar_rate_hz.toFixed(1)} Hz`],
    ['duration', formatSeconds(f.duration_s)],
    ['stereo pairs', f.images],
    ['ground truth', f.has_ground_truth ? 'yes' : 'no'],
    ['path length (odometry)', `${f.path_length_m.toFixed(1)} m`],
    ['extent (odometry)', `x ${f.extent.x.map((v) => v.toFixed(1)).join(' … ')} m, y ${f.extent.y.map((v) => v.toFixed(1)).join(' … ')} m`],
    ['run profile (auto)', f.profile ? `${f.profile.name}: ${(f.profile.reasons || []).join('; ')}` : '–'],
    ['size', formatBytes(dataset.size_bytes)],
    ['sha256', dataset.sha256],
  ];
  return h(
    'div',
    {},
    h('table', { class: 'facts', 'data-facts': dataset.id }, h('tbody', {}, rows.map(([k, v]) => h('tr', {}, h('th', {}, k), h('td', {}, String(v)))))),
    f.warnings?.length ? h('ul', { class: 'warnings' }, f.warnings.map((w) => h('li', {}, w))) : null,
  );
}

function uploadPanel(onUploaded) {
  const file = h('input', { type: 'file', id: 'upload-file', accept: '.zip,.tar,.tar.gz,.tgz,.log,.gz,.clf' });
  const name = h('input', { type: 'text', id: 'upload-name', placeholder: 'a label (the file name by default)', maxlength: '200' });
  const button = h('button', { type: 'submit', id: 'upload-start' }, 'Upload');
  const bar = h('progress', { id: 'upload-progress', max: '100', value: '0', hidden: true });
  const status = h('div', { id: 'upload-status' });
  const result = h('div', { id: 'upload-result' });
  const zone = h(
    'label',
    { class: 'dropzone', for: 'upload-file' },
    h('strong', {}, 'Drop a dataset archive (.zip, .tar.gz) or a CARMEN log here'),
    h('span', {}, ' or choose a file'),
  );
  zone.addEventListener('dragover', (event) => {
    event.preventDefault();
    zone.classList.add('over');
  });
  zone.addEventListener('dragleave', () => zone.classList.remove('over'));
  zone.addEventListener('drop', (event) => {
    event.preventDefault();
    zone.classList.remove('over');
    if (event.dataTransfer.files.length) file.files = event.dataTransfer.files;
  });
  const form = h('form', { class: 'panel', id: 'upload-form' }, h('h2', {}, 'Upload'), zone, file, h('label', { for: 'upload-name' }, 'Name'), name, button, bar, status, result);
  form.addEventListener('submit', async (event) => {
    event.preventDefault();
    const chosen = file.files[0];
    if (!chosen) {
      replace(status, notice('error', 'Choose a file first.'));
      return;
    }
    button.disabled = true;
    bar.hidden = false;
    replace(result);
    const label = name.value.trim() || chosen.name.replace(/\.(zip|tar\.gz|tgz|tar|log\.gz|log|gz)$/i, '') || 'dataset';
    try {
      const dataset = await uploadDataset(chosen, label, (done, total, note) => {
        bar.value = total ? (100 * done) / total : 0;
        replace(status, h('p', { class: 'muted' }, `${formatBytes(done)} of ${formatBytes(total)} (${bar.value.toFixed(0)} %)${note ? ` · ${note}` : ''}`));
      });
      replace(status, notice('ok', `Dataset "${dataset.name}" is ready (${dataset.id}).`));
      replace(result, factsTable(dataset), h('p', {}, h('a', { class: 'button', href: `#/new/${encodeURIComponent(dataset.id)}` }, 'Start a job on it')));
      onUploaded();
    } catch (exc) {
      replace(status, notice('error', `Upload refused: ${exc.message}`));
    } finally {
      button.disabled = false;
    }
  });
  return form;
}

export function datasetsView(root) {
  const list = h('div', { id: 'datasets' });
  async function refresh() {
    try {
      const page = await getJson('/v1/datasets?limit=200');
      if (!page.data.length) {
        replace(list, notice('info', 'No datasets yet for this key.'));
        return;
      }
      replace(
        list,
        h(
          'table',
          { class: 'table', id: 'datasets-table' },
          h('thead', {}, h('tr', {}, ['Name', 'Id', 'Format', 'Scans', 'Duration', 'Images', 'Ground truth', 'Uploaded', ''].map((t) => h('th', {}, t)))),
          h(
            'tbody',
            {},
            page.data.map((d) => {
              const remove = h('button', { type: 'button', class: 'small danger' }, 'Delete');
              remove.addEventListener('click', async () => {
                try {
                  await sendJson(datasetPath(d.id), 'DELETE');
                  refresh();
                } catch (exc) {
                  list.prepend(notice('error', exc.message));
                }
              });
              return h(
                'tr',
                { 'data-dataset': d.id },
                h('td', {}, d.name),
                h('td', {}, d.id),
                h('td', {}, d.format),
                h('td', {}, d.facts.scans),
                h('td', {}, formatSeconds(d.facts.duration_s)),
                h('td', {}, d.facts.images),
                h('td', {}, d.facts.has_ground_truth ? 'yes' : 'no'),
                h('td', {}, formatTime(d.created_at)),
                h('td', {}, h('a', { class: 'button small', href: `#/new/${encodeURIComponent(d.id)}` }, 'New job'), ' ', remove),
              );
            }),
          ),
        ),
      );
    } catch (exc) {
      replace(list, notice('error', exc.message));
    }
  }
  root.append(uploadPanel(refresh), h('section', { class: 'panel' }, h('h2', {}, 'Datasets of this key'), list));
  refresh();
  return () => {};
}
