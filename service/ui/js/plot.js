// A line plot in SVG: a few series over a shared x axis, with ticks and a legend.

import { svg } from './dom.js';

function niceStep(span, count) {
  const raw = span / Math.max(1, count);
  const power = 10 ** Math.floor(Math.log10(raw || 1));
  const scaled = raw / power;
  return power * (scaled < 1.5 ? 1 : scaled < 3.5 ? 2 : scaled < 7.5 ? 5 : 10);
}

function ticks(lo, hi, count) {
  const step = niceStep(hi - lo, count);
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(v);
  return { values: out, step };
}

const label = (v, step) => (step >= 1 ? v.toFixed(0) : v.toFixed(Math.min(4, -Math.floor(Math.log10(step)))));

// series: [{name, x: Float64Array, y: Float64Array, className}]
export function linePlot(series, { xLabel, yLabel, width = 760, height = 260 } = {}) {
  const m = { left: 56, right: 16, top: 12, bottom: 40 };
  const w = width - m.left - m.right;
  const hgt = height - m.top - m.bottom;
  let xMax = 0;
  let yMax = 0;
  for (const s of series) {
    for (let i = 0; i < s.x.length; i += 1) {
      xMax = Math.max(xMax, s.x[i]);
      yMax = Math.max(yMax, s.y[i]);
    }
  }
  xMax = xMax || 1;
  yMax = (yMax || 1) * 1.05;
  const sx = (v) => m.left + (v / xMax) * w;
  const sy = (v) => m.top + hgt - (v / yMax) * hgt;
  const root = svg('svg', {
    viewBox: `0 0 ${width} ${height}`,
    class: 'plot',
    role: 'img',
    'aria-label': `${yLabel} against ${xLabel}`,
  });
  const xt = ticks(0, xMax, 8);
  const yt = ticks(0, yMax, 5);
  for (const v of yt.values) {
    root.append(svg('line', { class: 'grid', x1: m.left, x2: m.left + w, y1: sy(v), y2: sy(v) }));
    root.append(svg('text', { class: 'tick', x: m.left - 6, y: sy(v) + 4, 'text-anchor': 'end' }, label(v, yt.step)));
  }
  for (const v of xt.values) {
    root.append(svg('text', { class: 'tick', x: sx(v), y: m.top + hgt + 16, 'text-anchor': 'middle' }, label(v, xt.step)));
  }
  root.append(svg('line', { class: 'axis', x1: m.left, x2: m.left + w, y1: m.top + hgt, y2: m.top + hgt }));
  root.append(svg('line', { class: 'axis', x1: m.left, x2: m.left, y1: m.top, y2: m.top + hgt }));
  root.append(svg('text', { class: 'axis-label', x: m.left + w / 2, y: height - 4, 'text-anchor': 'middle' }, xLabel));
  root.append(
    svg('text', { class: 'axis-label', x: 12, y: m.top + hgt / 2, transform: `rotate(-90 12 ${m.top + hgt / 2})`, 'text-anchor': 'middle' }, yLabel),
  );
  series.forEach((s, k) => {
    // At most ~2 points per pixel column: the path stays light for long drives.
    const stride = Math.max(1, Math.floor(s.x.length / (2 * w)));
    const points = [];
    for (let i = 0; i < s.x.length; i += stride) points.push(`${sx(s.x[i]).toFixed(1)},${sy(s.y[i]).toFixed(1)}`);
    root.append(svg('polyline', { class: `series ${s.className}`, points: points.join(' ') }));
    root.append(svg('rect', { class: `swatch ${s.className}`, x: m.left + 12, y: m.top + 6 + 18 * k, width: 14, height: 4 }));
    root.append(svg('text', { class: 'legend', x: m.left + 32, y: m.top + 11 + 18 * k }, s.name));
  });
  return root;
}
