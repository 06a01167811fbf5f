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

// The occupancy grid as images of decreasing detail (2, 4, 8 ... cells per pixel, an
// occupied cell winning its block), drawn when first needed: at any zoom a cell covers
// at least one screen pixel, so walls never drop out when zoomed out.
function occupancyLevels(grid, meta, urls) {
  const [ox, oy] = meta.origin;
  const res = meta.resolution;
  const top = oy + grid.shape[0] * res;
  const levels = new Map();
  async function build(step) {
    const { canvas, step: used } = drawGrid(grid, step);
    const url = await canvasUrl(canvas);
    urls.push(url);
    const cell = res * used;
    return { url, bounds: L.latLngBounds([top - canvas.height * cell, ox], [top, ox + canvas.width * cell]) };
  }
  return {
    extent: L.latLngBounds([oy, ox], [top, ox + grid.shape[1] * res]),
    at(zoom) {
      const cellPx = res * 2 ** zoom; // CRS.Simple: one metre is 2^zoom pixels
      const step = cellPx >= 1 ? 1 : 2 ** Math.ceil(Math.log2(1 / cellPx));
      if (!levels.has(step)) levels.set(step, build(step));
      return levels.get(step);
    },
  };
}

async function imageLayer(jobId, names, { png, json }) {
  if (!names.has(png) || !names.has(json)) return null;
  const meta = JSON.parse(await (await getBlob(artifactPath(jobId, json))).text());
  const url = URL.createObjectURL(await getBlob(artifactPath(jobId, png)));
  const [rows, cols] = meta.shape;
  const [ox, oy] = meta.origin;
  const res = meta.resolution;
  return { layer: L.imageOverlay(url, [[oy, ox], [oy + rows * res, ox + cols * res]]), url, cell: res };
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
  let overlays = {};
  const cellSizes = []; // {layer, cell}: image layers and their cell size (m)
  let bounds = null;

  let occupancy = null;
  if (names.has('occupancy.npy') && names.has('occupancy.json')) {
    const meta = JSON.parse(await (await getBlob(artifactPath(jobId, 'occupancy.json'))).text());
    const grid = parseNpy(await (await getBlob(artifactPath(jobId, 'occupancy.npy'))).arrayBuffer());
    occupancy = occupancyLevels(grid, meta, urls);
    bounds = occupancy.extent;
  }
  const texture = await imageLayer(jobId, names, { png: 'texture.png', json: 'texture.json' });
  if (texture) {
    urls.push(texture.url);
    overlays[swatch('cells-texture', 'Texture')] = texture.layer.addTo(map);
    cellSizes.push({ layer: texture.layer, cell: texture.cell });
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
  // The texture drawn as crisp cells once a cell covers a screen pixel or more, smoothly
  // shrunk below that (a photo-like image: averaging is right there).
  const cellLayers = cellSizes.filter(({ layer }) => layer);
  const sharpen = () => {
    for (const { layer, cell } of cellLayers) {
      layer.getElement()?.classList.toggle('map-cells', cell * 2 ** map.getZoom() >= 1);
    }
  };
  map.on('zoomend', sharpen);
  if (bounds) map.fitBounds(bounds, { padding: [12, 12] });
  else map.setView([0, 0], 0);
  if (occupancy) {
    // Drawn at the level of detail of the fitted zoom, under the other layers.
    const first = await occupancy.at(map.getZoom());
    const layer = L.imageOverlay(first.url, first.bounds, { className: 'map-cells' }).addTo(map);
    layer.bringToBack();
    overlays = { [swatch('cells-occupancy', 'Occupancy')]: layer, ...overlays };
    map.on('zoomend', async () => {
      const level = await occupancy.at(map.getZoom());
      layer.setUrl(level.url);
      layer.setBounds(level.bounds);
    });
  }
  L.control.layers(null, overlays, { collapsed: false, position: 'topright' }).addTo(map);
  L.control.scale({ imperial: false, maxWidth: 200, position: 'bottomleft' }).addTo(map);
  new CursorControl().addTo(map);
  sharpen();
  return {
    map,
    layers: overlays,
    destroy() {
      map.remove();
      urls.forEach((u) => URL.revokeObjectURL(u));
    },
  };
}
