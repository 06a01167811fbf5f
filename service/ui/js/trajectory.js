// Trajectories in the browser: TUM files (t x y z qx qy qz qw, t in seconds), the error of
// an estimate against ground truth over time, after the same SE(2) alignment
// slam_core.metrics uses (Umeyama without scale; the reference interpolated linearly at
// the estimate's stamps inside their common span).

export function parseTum(text, file = 'trajectory') {
  const t = [];
  const x = [];
  const y = [];
  const lines = text.split('\n');
  for (let i = 0; i < lines.length; i += 1) {
    const line = lines[i].trim();
    if (!line || line.startsWith('#')) continue;
    const cells = line.split(/\s+/);
    if (cells.length < 8) throw new Error(`${file}, line ${i + 1}: expected 8 columns, got ${cells.length}`);
    t.push(Number(cells[0]));
    x.push(Number(cells[1]));
    y.push(Number(cells[2]));
  }
  return { t: Float64Array.from(t), x: Float64Array.from(x), y: Float64Array.from(y) };
}

// Reference positions at the stamps of ``est`` that fall inside the reference's span.
function matched(est, ref) {
  const idx = [];
  const rx = [];
  const ry = [];
  let j = 0;
  const n = ref.t.length;
  for (let i = 0; i < est.t.length; i += 1) {
    const ti = est.t[i];
    if (ti < ref.t[0] || ti > ref.t[n - 1]) continue;
    while (j < n - 2 && ref.t[j + 1] < ti) j += 1;
    const span = ref.t[j + 1] - ref.t[j];
    const w = span > 0 ? (ti - ref.t[j]) / span : 0;
    idx.push(i);
    rx.push(ref.x[j] + w * (ref.x[j + 1] - ref.x[j]));
    ry.push(ref.y[j] + w * (ref.y[j + 1] - ref.y[j]));
  }
  return { idx, rx, ry };
}

// Rotation angle and translation minimising sum |R p + t - q|^2 over matched points.
function alignSe2(px, py, qx, qy) {
  const n = px.length;
  let mpx = 0, mpy = 0, mqx = 0, mqy = 0;
  for (let i = 0; i < n; i += 1) {
    mpx += px[i]; mpy += py[i]; mqx += qx[i]; mqy += qy[i];
  }
  mpx /= n; mpy /= n; mqx /= n; mqy /= n;
  let dot = 0, cross = 0;
  for (let i = 0; i < n; i += 1) {
    const ax = px[i] - mpx, ay = py[i] - mpy, bx = qx[i] - mqx, by = qy[i] - mqy;
    dot += ax * bx + ay * by;
    cross += ax * by - ay * bx;
  }
  const theta = Math.atan2(cross, dot);
  const c = Math.cos(theta), s = Math.sin(theta);
  return { c, s, tx: mqx - (c * mpx - s * mpy), ty: mqy - (s * mpx + c * mpy) };
}

// Per-stamp position error (m) of ``est`` against ``ref``, raw and SE(2)-aligned, with
// the RMSE of each; time in seconds from the first matched stamp.
export function errorOverTime(est, ref) {
  const { idx, rx, ry } = matched(est, ref);
  if (idx.length < 2) return null;
  const px = idx.map((i) => est.x[i]);
  const py = idx.map((i) => est.y[i]);
  const { c, s, tx, ty } = alignSe2(px, py, rx, ry);
  const t0 = est.t[idx[0]];
  const time = new Float64Array(idx.length);
  const raw = new Float64Array(idx.length);
  const aligned = new Float64Array(idx.length);
  let sumRaw = 0, sumAligned = 0;
  for (let k = 0; k < idx.length; k += 1) {
    time[k] = est.t[idx[k]] - t0;
    raw[k] = Math.hypot(px[k] - rx[k], py[k] - ry[k]);
    aligned[k] = Math.hypot(c * px[k] - s * py[k] + tx - rx[k], s * px[k] + c * py[k] + ty - ry[k]);
    sumRaw += raw[k] ** 2;
    sumAligned += aligned[k] ** 2;
  }
  return {
    time,
    raw,
    aligned,
    rmseRaw: Math.sqrt(sumRaw / idx.length),
    rmseAligned: Math.sqrt(sumAligned / idx.length),
  };
}
