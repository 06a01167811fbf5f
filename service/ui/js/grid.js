// The occupancy grid in the browser: occupancy.npy (float32 log-odds, row 0 = lowest y)
// drawn into a canvas north up, in the colours of occupancy.png, at most MAX_SIDE pixels
// a side, shrunk by blocks where asked (an occupied cell in a block wins, so walls stay
// visible at every zoom).

export const COLOURS = {
  unknown: [70, 70, 110],
  free: [0, 0, 0],
  occupied: [255, 255, 255],
};
const MAX_SIDE = 8192;

// A .npy file (format 1.0-3.0, little-endian float32, C order) -> {shape, data}.
export function parseNpy(buffer, file = 'occupancy.npy') {
  const bytes = new Uint8Array(buffer);
  const magic = String.fromCharCode(...bytes.slice(1, 6));
  if (bytes[0] !== 0x93 || magic !== 'NUMPY') throw new Error(`${file}: not a .npy file`);
  const view = new DataView(buffer);
  const major = bytes[6];
  const headerLength = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder('latin1').decode(bytes.slice(start, start + headerLength));
  const descr = /'descr':\s*'([^']+)'/.exec(header)?.[1];
  const fortran = /'fortran_order':\s*(True|False)/.exec(header)?.[1];
  const shape = (/'shape':\s*\(([^)]*)\)/.exec(header)?.[1] || '')
    .split(',')
    .map((v) => v.trim())
    .filter(Boolean)
    .map(Number);
  if (descr !== '<f4' || fortran !== 'False' || shape.length !== 2) {
    throw new Error(`${file}: expected a 2-D little-endian float32 array, got ${descr} ${shape}`);
  }
  const offset = start + headerLength;
  const count = shape[0] * shape[1];
  const data =
    offset % 4 === 0
      ? new Float32Array(buffer, offset, count)
      : new Float32Array(buffer.slice(offset, offset + 4 * count));
  return { shape, data };
}

// A canvas of the grid, north up, ``step`` cells (at least) per pixel: a pixel is occupied
// if any of its cells is, else free if any is, else unknown.
export function drawGrid({ shape, data }, minStep = 1) {
  const [rows, cols] = shape;
  const step = Math.max(minStep, Math.ceil(Math.max(rows, cols) / MAX_SIDE));
  const height = Math.ceil(rows / step);
  const width = Math.ceil(cols / step);
  const canvas = document.createElement('canvas');
  canvas.width = width;
  canvas.height = height;
  const context = canvas.getContext('2d');
  const image = context.createImageData(width, height);
  const px = image.data;
  for (let pr = 0; pr < height; pr += 1) {
    const top = rows - 1 - pr * step; // picture row 0 = the largest y
    for (let pc = 0; pc < width; pc += 1) {
      let occupied = false;
      let free = false;
      for (let r = top; r > top - step && r >= 0; r -= 1) {
        const base = r * cols;
        for (let c = pc * step; c < (pc + 1) * step && c < cols; c += 1) {
          const v = data[base + c];
          if (v > 0) occupied = true;
          else if (v < 0) free = true;
        }
      }
      const colour = occupied ? COLOURS.occupied : free ? COLOURS.free : COLOURS.unknown;
      const o = 4 * (pr * width + pc);
      px[o] = colour[0];
      px[o + 1] = colour[1];
      px[o + 2] = colour[2];
      px[o + 3] = 255;
    }
  }
  context.putImageData(image, 0, 0);
  return { canvas, step };
}

export function canvasUrl(canvas) {
  return new Promise((resolve, reject) => {
    canvas.toBlob((blob) => (blob ? resolve(URL.createObjectURL(blob)) : reject(new Error('canvas is empty'))), 'image/png');
  });
}
