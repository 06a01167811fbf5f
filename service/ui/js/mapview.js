// The result map: Leaflet with CRS.Simple, one map unit = one metre (lat = y, lng = x, so
// north is up), the occupancy grid from occupancy.npy/json, the texture overlay from
// texture.png/json, the SLAM path, dead reckoning and ground truth as lines; layer
// toggles, a scale bar and the cursor's coordinates in metres.

import { artifactPath, getBlob } from './api.js';
import { canvasUrl, drawGrid, parseNpy } from './grid.js';

/* global L */

const LINE_STYLES = {
  slam: { color: '#ff2828', weight: 2 },
  dead_reckoning: { color: '#3ca0ff', weight: 2 },
  ground_truth: { color: '#40d080', weight: 2, dashArray: '6 4' },
};

// A layer's name in the layers control (Leaflet sets it as HTML: only these constants go
// there, with a class for the colour, no inline style).
const swatch = (className, label) => `<span class="swatch ${className}"></span>${label}`;

const latLngs = (traj) => Array.from(traj.x, (x, i) => [traj.y[i], x]);

const CursorControl = L.Control.extend({
  options: { position: 'bottomright' },
  onAdd(map) {
    const box = L.DomUtil.create('div', 'leaflet-bar map-cursor');
    box.textContent = 'x –, y – (m)';
    map.on('mousemove', (e) => {
      box.textContent = `x ${e.latlng.lng.toFixed(2)} m, y ${e.latlng.lat.toFixed(2)} m`;
    });
    map.on('mouseout', () => {
      box.textContent = 'x –, y – (m)';
    });
    return box;
  },
});

async function imageLayer(jobId, names, { png, json }, className) {
  if (!names.has(png) || !names.has(json)) return null;
  const meta = JSON.parse(await (await getBlob(artifactPath(jobId, json))).text());
  const url = URL.createObjectURL(await getBlob(artifactPath(jobId, png)));
  const [rows, cols] = meta.shape;
  const [ox, oy] = meta.origin;
  const res = meta.resolution;
  return { layer: L.imageOverlay(url, [[oy, ox], [oy + rows * res, ox + cols * res]], { className }), url };
}

// Draw the map of a finished job into ``element``; trajectories: {slam, dead_reckoning,
// ground_truth?} parsed TUM. Returns { map, layers, destroy }.
export async function showResultMap(element, jobId, artifactNames, trajectories) {
  const names = new Set(artifactNames);
  const urls = [];
  const map = L.map(element, {
    crs: L.CRS.Simple,
    minZoom: -6,
    maxZoom: 6,
    zoomSnap: 0.25,
    attributionControl: false,
    preferCanvas: true,
  });
  const overlays = {};
  let bounds = null;

  if (names.has('occupancy.npy') && names.has('occupancy.json')) {
    const meta = JSON.parse(await (await getBlob(artifactPath(jobId, 'occupancy.json'))).text());
    const grid = parseNpy(await (await getBlob(artifactPath(jobId, 'occupancy.npy'))).arrayBuffer());
    const { canvas, step } = drawGrid(grid);
    const url = await canvasUrl(canvas);
    urls.push(url);
    const [ox, oy] = meta.origin;
    const cell = meta.resolution * step;
    const top = oy + grid.shape[0] * meta.resolution;
    bounds = L.latLngBounds([top - canvas.height * cell, ox], [top, ox + canvas.width * cell]);
    overlays[swatch('cells-occupancy', 'Occupancy')] = L.imageOverlay(url, bounds, { className: 'map-cells' }).addTo(map);
  }
  const texture = await imageLayer(jobId, names, { png: 'texture.png', json: 'texture.json' }, 'map-cells');
  if (texture) {
    urls.push(texture.url);
    overlays[swatch('cells-texture', 'Texture')] = texture.layer.addTo(map);
  }
  // Drawn in this order: the SLAM path on top.
  const lineNames = { ground_truth: 'Ground truth', dead_reckoning: 'Dead reckoning', slam: 'SLAM path' };
  for (const [key, label] of Object.entries(lineNames)) {
    const traj = trajectories[key];
    if (!traj || traj.x.length < 2) continue;
    const line = L.polyline(latLngs(traj), LINE_STYLES[key]).addTo(map);
    overlays[swatch(`line-${key}`, label)] = line;
    bounds = bounds ? bounds.extend(line.getBounds()) : line.getBounds();
  }
  L.control.layers(null, overlays, { collapsed: false, position: 'topright' }).addTo(map);
  L.control.scale({ imperial: false, maxWidth: 200, position: 'bottomleft' }).addTo(map);
  new CursorControl().addTo(map);
  if (bounds) map.fitBounds(bounds, { padding: [12, 12] });
  else map.setView([0, 0], 0);
  return {
    map,
    layers: overlays,
    destroy() {
      map.remove();
      urls.forEach((u) => URL.revokeObjectURL(u));
    },
  };
}
