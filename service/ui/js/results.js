// A succeeded job's results: the map viewer, the video, the error over time against
// ground truth, the summary's figures, the pictures, and a download link for every
// artefact (and the all-in-one zip when the API has it).

import { artifactPath, datasetPath, download, exists, getBlob, getJson, jobPath } from './api.js';
import { formatBytes, formatSeconds, h, notice } from './dom.js';
import { showResultMap } from './mapview.js';
import { linePlot } from './plot.js';
import { errorOverTime, parseTum } from './trajectory.js';

const IMAGE = /\.(png|webp|jpe?g|gif)$/i;

async function textOf(path) {
  return (await getBlob(path)).text();
}

async function trajectoryOf(jobId, names, name) {
  return names.has(name) ? parseTum(await textOf(artifactPath(jobId, name)), name) : null;
}

async function groundTruthOf(job) {
  try {
    return parseTum(await textOf(`${datasetPath(job.dataset_id)}/ground_truth.tum`), 'ground_truth.tum');
  } catch {
    return null; // no ground truth (or the dataset was deleted)
  }
}

function downloadButton(label, path, name, id) {
  const button = h('button', { type: 'button', class: 'small', 'data-download': name, id }, label);
  button.addEventListener('click', async () => {
    button.disabled = true;
    try {
      await download(path, name);
    } catch (exc) {
      button.after(notice('error', exc.message));
    } finally {
      button.disabled = false;
    }
  });
  return button;
}

function downloads(job, artifacts, zipAvailable) {
  return h(
    'section',
    { class: 'panel', id: 'downloads' },
    h('h2', {}, 'Downloads'),
    zipAvailable ? h('p', {}, downloadButton('All artefacts (zip)', `${jobPath(job.id)}/artifacts.zip`, `${job.id}.zip`, 'download-all')) : null,
    h(
      'table',
      { class: 'table' },
      h('thead', {}, h('tr', {}, ['File', 'Size', 'Type', 'SHA-256', ''].map((t) => h('th', {}, t)))),
      h(
        'tbody',
        {},
        artifacts.map((a) =>
          h(
            'tr',
            {},
            h('td', {}, a.name),
            h('td', {}, formatBytes(a.size)),
            h('td', {}, a.media_type),
            h('td', {}, h('code', { title: a.sha256 }, a.sha256.slice(0, 12))),
            h('td', {}, downloadButton('Download', artifactPath(job.id, a.name), a.name)),
          ),
        ),
      ),
    ),
  );
}

function figure(label, value) {
  return h('div', { class: 'figure' }, h('div', { class: 'figure-value' }, value), h('div', { class: 'figure-label' }, label));
}

function summaryFigures(summary) {
  const error = summary.trajectory_error;
  const fmt = (v, unit = '', digits = 3) => (typeof v === 'number' && Number.isFinite(v) ? `${v.toFixed(digits)}${unit}` : '–');
  const items = [
    figure('scans processed', String(summary.scans_processed ?? '–')),
    figure('total time', formatSeconds(summary.timings_s?.total)),
    figure('scans per second (end to end)', fmt(summary.scans_per_second?.end_to_end, '', 0)),
    figure('resamplings', String(summary.filter?.resamples ?? '–')),
    figure('mean N_eff', fmt(summary.filter?.neff?.mean, '', 1)),
  ];
  if (error) {
    items.push(
      figure('SLAM error, aligned RMSE', fmt(error.slam?.aligned?.rmse, ' m')),
      figure('dead reckoning error, aligned RMSE', fmt(error.dead_reckoning?.aligned?.rmse, ' m')),
      figure('SLAM / dead reckoning', fmt(error.slam_over_dead_reckoning, '', 3)),
    );
  }
  const profile = summary.profile;
  if (profile?.name) items.unshift(figure('profile chosen', profile.name));
  const timings = Object.entries(summary.timings_s || {}).filter(([, v]) => typeof v === 'number');
  return h(
    'section',
    { class: 'panel', id: 'summary' },
    h('h2', {}, 'Summary'),
    h('div', { class: 'figures' }, items),
    profile?.name
      ? h(
          'div',
          { id: 'profile-choice' },
          h('p', {}, `Profile '${profile.name}': ${(profile.reasons || []).join('; ') || 'no reasons given'}.`),
          Object.keys(profile.applied || {}).length
            ? h('p', { class: 'muted' }, `It set: ${Object.entries(profile.applied).map(([k, v]) => `${k} = ${JSON.stringify(v)}`).join(', ')}.`)
            : h('p', { class: 'muted' }, 'It set no field (the defaults are its values).'),
        )
      : null,
    timings.length
      ? h('table', { class: 'facts' }, h('tbody', {}, timings.map(([k, v]) => h('tr', {}, h('th', {}, `time: ${k}`), h('td', {}, formatSeconds(v))))))
      : null,
  );
}

function errorPlot(slam, deadReckoning, truth) {
  const slamError = errorOverTime(slam, truth);
  if (!slamError) return null;
  const drError = deadReckoning ? errorOverTime(deadReckoning, truth) : null;
  const series = [{ name: `SLAM (RMSE ${slamError.rmseAligned.toFixed(3)} m)`, x: slamError.time, y: slamError.aligned, className: 'slam' }];
  if (drError) {
    series.push({ name: `dead reckoning (RMSE ${drError.rmseAligned.toFixed(3)} m)`, x: drError.time, y: drError.aligned, className: 'dead-reckoning' });
  }
  const section = h(
    'section',
    { class: 'panel', id: 'error-plot' },
    h('h2', {}, 'Position error against ground truth'),
    h('p', { class: 'muted' }, 'After the best SE(2) alignment of each path to the ground truth (as summary.json).'),
    linePlot(series, { xLabel: 'time (s)', yLabel: 'error (m)' }),
  );
  section.dataset.rmseSlam = String(slamError.rmseAligned);
  if (drError) section.dataset.rmseDeadReckoning = String(drError.rmseAligned);
  return section;
}

// Fill ``root``; returns a function that releases the map and the blob URLs.
export async function showResults(root, job) {
  const urls = [];
  const list = await getJson(`${jobPath(job.id)}/artifacts`);
  const artifacts = list.data;
  const names = new Set(artifacts.map((a) => a.name));
  const mapBox = h('div', { id: 'result-map', class: 'result-map' });
  const mapPanel = h('section', { class: 'panel' }, h('h2', {}, 'Map'), mapBox);
  root.append(mapPanel);

  const [slam, deadReckoning, truth, zipAvailable] = await Promise.all([
    trajectoryOf(job.id, names, 'trajectory.tum'),
    trajectoryOf(job.id, names, 'dead_reckoning.tum'),
    groundTruthOf(job),
    exists(`${jobPath(job.id)}/artifacts.zip`),
  ]);
  let viewer = null;
  try {
    viewer = await showResultMap(mapBox, job.id, artifacts.map((a) => a.name), {
      slam,
      dead_reckoning: deadReckoning,
      ground_truth: truth,
    });
    mapBox.dataset.ready = 'yes';
  } catch (exc) {
    mapPanel.append(notice('error', `The map could not be drawn: ${exc.message}`));
  }

  if (names.has('slam.mp4')) {
    const url = URL.createObjectURL(await getBlob(artifactPath(job.id, 'slam.mp4')));
    urls.push(url);
    root.append(h('section', { class: 'panel' }, h('h2', {}, 'Video'), h('video', { id: 'result-video', src: url, controls: true, preload: 'auto' })));
  }
  if (slam && truth) {
    const plot = errorPlot(slam, deadReckoning, truth);
    if (plot) root.append(plot);
  }
  if (names.has('summary.json')) {
    root.append(summaryFigures(JSON.parse(await textOf(artifactPath(job.id, 'summary.json')))));
  }
  const pictures = artifacts.filter((a) => IMAGE.test(a.name));
  if (pictures.length) {
    const gallery = h('div', { class: 'gallery' });
    root.append(h('section', { class: 'panel' }, h('h2', {}, 'Pictures'), gallery));
    for (const a of pictures) {
      const url = URL.createObjectURL(await getBlob(artifactPath(job.id, a.name)));
      urls.push(url);
      gallery.append(h('figure', {}, h('img', { src: url, alt: a.name }), h('figcaption', {}, a.name)));
    }
  }
  root.append(downloads(job, artifacts, zipAvailable));
  return () => {
    viewer?.destroy();
    urls.forEach((u) => URL.revokeObjectURL(u));
  };
}
