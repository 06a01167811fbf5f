// The job form, generated from the API's own JSON schema (GET /openapi.json: JobCreate and
// the RunParams it refers to): one input per field with its type, bounds, default and
// description, grouped, nested models (texture, texture.sgbm) as their own groups. Only
// the fields changed from their defaults are sent, as the API expects; the effective
// parameters (defaults plus changes) are shown before submitting.

import { h } from './dom.js';

// Groups of RunParams by field name, in the model's own order of sections. A field the
// schema marks with "group" (or "x-group") goes there instead; a field in neither place
// goes to "Other", so a new parameter always appears in the form.
const GROUPS = [
  ['Profile and filter size', ['profile', 'particles', 'scan_stride', 'seed', 'max_scans']],
  ['Lidar points', ['min_range', 'max_range', 'z_min', 'z_max', 'min_points']],
  ['Occupancy grid', ['resolution', 'tile_size', 'log_odds_hit', 'log_odds_free', 'log_odds_clamp']],
  [
    'Observation model and weights',
    [
      'offsets_k', 'yaw_offsets', 'yaw_step_deg', 'correlation', 'field_sigma', 'offset_sigma',
      'yaw_sigma_deg', 'heading_sigma_deg', 'heading_distance', 'move_to_best', 'temperature',
      'neff_threshold', 'resampling', 'map_update_from',
    ],
  ],
  ['Motion noise', ['noise_xy_frac', 'noise_yaw_frac', 'noise_yaw_per_m', 'noise_xy_floor', 'noise_yaw_floor']],
  ['Updates and bad input', ['update_distance', 'update_yaw', 'max_speed', 'max_yaw_rate']],
  ['Loop closure (pose-graph back end)', ['loop_closure', 'loop_closure_keyframe']],
  ['Frames, video and recording', ['frame_every', 'frame_max_side', 'video', 'video_fps', 'rerun']],
];
const GROUP_OF = new Map(GROUPS.flatMap(([group, names]) => names.map((n) => [n, group])));
// Groups in this order: the table's, then nested models (texture, ...), then the rest.
const groupRank = (name) => {
  const i = GROUPS.findIndex(([group]) => group === name);
  if (i >= 0) return i;
  return { Other: 1000, Service: 1001 }[name] ?? 500;
};

export async function loadJobSchema() {
  const response = await fetch('/openapi.json', { credentials: 'omit', cache: 'no-cache' });
  if (!response.ok) throw new Error(`the API's schema is unavailable (HTTP ${response.status})`);
  const spec = await response.json();
  const schemas = spec.components?.schemas || {};
  const resolve = (schema) => {
    let s = schema;
    while (s && s.$ref) s = schemas[s.$ref.split('/').pop()];
    return s || {};
  };
  const jobCreate = resolve(schemas.JobCreate);
  if (!jobCreate.properties?.params) throw new Error('the API schema has no JobCreate.params');
  return { jobCreate, resolve };
}

// One field: its path, type, nullability, enum, bounds, default and help.
function describeField(path, schema, resolve, defaultValue) {
  let s = schema;
  let nullable = false;
  if (s.anyOf) {
    const branches = s.anyOf.map(resolve);
    nullable = branches.some((b) => b.type === 'null');
    s = { ...s, ...(branches.find((b) => b.type !== 'null') || {}) };
  }
  return {
    path,
    name: path.join('.'),
    type: s.type || 'string',
    enum: s.enum,
    nullable,
    default: 'default' in schema ? schema.default : defaultValue,
    minimum: s.minimum,
    maximum: s.maximum,
    exclusiveMinimum: s.exclusiveMinimum,
    exclusiveMaximum: s.exclusiveMaximum,
    description: schema.description || s.description || '',
    title: schema.title || s.title || path[path.length - 1],
    group: schema.group || schema['x-group'] || s.group || s['x-group'],
  };
}

// Flatten a model into fields; nested models become groups named by their path.
function collectFields(schema, resolve, path, groupName, out) {
  const model = resolve(schema);
  for (const [name, raw] of Object.entries(model.properties || {})) {
    const target = resolve(raw.anyOf ? raw.anyOf.find((b) => resolve(b).properties) || raw : raw);
    if (target.properties) {
      const label = [...path, name].join('.');
      collectFields(target, resolve, [...path, name], label, out);
      continue;
    }
    const field = describeField([...path, name], raw, resolve, null);
    field.group = field.group || groupName || GROUP_OF.get(name) || 'Other';
    out.push(field);
  }
  return out;
}

export function boundsText(f) {
  const parts = [];
  if (f.minimum !== undefined) parts.push(`≥ ${f.minimum}`);
  if (f.exclusiveMinimum !== undefined) parts.push(`> ${f.exclusiveMinimum}`);
  if (f.maximum !== undefined) parts.push(`≤ ${f.maximum}`);
  if (f.exclusiveMaximum !== undefined) parts.push(`< ${f.exclusiveMaximum}`);
  return parts.join(', ');
}

// The value of an input, or {error}.
function readField(f, input) {
  if (f.type === 'boolean' && !f.nullable) return { value: input.checked };
  const raw = input.value.trim();
  if (raw === '' || raw === 'null') {
    return f.nullable ? { value: null } : { error: 'a value is required' };
  }
  if (f.type === 'boolean') return { value: raw === 'true' };
  if (f.type === 'integer' || f.type === 'number') {
    const value = Number(raw);
    if (!Number.isFinite(value)) return { error: `'${raw}' is not a number` };
    if (f.type === 'integer' && !Number.isInteger(value)) return { error: 'must be a whole number' };
    if (f.minimum !== undefined && value < f.minimum) return { error: `must be ≥ ${f.minimum}` };
    if (f.maximum !== undefined && value > f.maximum) return { error: `must be ≤ ${f.maximum}` };
    if (f.exclusiveMinimum !== undefined && value <= f.exclusiveMinimum) {
      return { error: `must be > ${f.exclusiveMinimum}` };
    }
    if (f.exclusiveMaximum !== undefined && value >= f.exclusiveMaximum) {
      return { error: `must be < ${f.exclusiveMaximum}` };
    }
    return { value };
  }
  return { value: raw };
}

function inputFor(f) {
  const id = `param-${f.name.replace(/\W/g, '-')}`;
  const common = { id, name: f.name, 'data-field': f.name, title: f.description };
  if (f.type === 'boolean' && !f.nullable) {
    return h('input', { ...common, type: 'checkbox', checked: f.default === true });
  }
  if (f.enum || f.type === 'boolean') {
    const options = f.enum ? f.enum.map(String) : ['true', 'false'];
    const select = h(
      'select',
      common,
      f.nullable ? h('option', { value: '' }, 'none (automatic)') : null,
      options.map((o) => h('option', { value: o }, o)),
    );
    select.value = f.default === null || f.default === undefined ? '' : String(f.default);
    return select;
  }
  const numeric = f.type === 'integer' || f.type === 'number';
  return h('input', {
    ...common,
    type: numeric ? 'number' : 'text',
    step: f.type === 'integer' ? '1' : 'any',
    min: f.minimum,
    max: f.maximum,
    value: f.default === null || f.default === undefined ? '' : String(f.default),
    placeholder: f.nullable ? 'none' : '',
    inputmode: numeric ? 'decimal' : undefined,
  });
}

function setPath(target, path, value) {
  let node = target;
  for (const key of path.slice(0, -1)) node = node[key] ??= {};
  node[path[path.length - 1]] = value;
}

// Build the form into ``container``; returns { read() -> {params, effective, errors} }.
export function buildParamForm(container, { jobCreate, resolve }) {
  const fields = collectFields(jobCreate.properties.params, resolve, [], null, []);
  const extra = Object.entries(jobCreate.properties)
    .filter(([name]) => name !== 'dataset_id' && name !== 'params')
    .map(([name, raw]) => ({ ...describeField([name], raw, resolve, null), group: 'Service', top: true }));
  const all = [...fields, ...extra];
  const inputs = new Map();
  const groups = new Map();
  for (const f of all) {
    if (!groups.has(f.group)) groups.set(f.group, []);
    groups.get(f.group).push(f);
  }
  let first = true;
  const ordered = [...groups].sort(([a], [b]) => groupRank(a) - groupRank(b));
  for (const [group, members] of ordered) {
    const body = h('div', { class: 'fields' });
    for (const f of members) {
      const input = inputFor(f);
      inputs.set(f.name, input);
      const bounds = boundsText(f);
      const hint = [
        f.default === null || f.default === undefined ? 'default: none' : `default: ${f.default}`,
        bounds,
      ].filter(Boolean).join(' · ');
      body.append(
        h(
          'div',
          { class: 'field', 'data-row': f.name },
          h('label', { for: input.id }, f.name),
          input,
          h('small', { class: 'hint' }, hint),
          f.description ? h('small', { class: 'help' }, f.description) : null,
          h('small', { class: 'field-error', 'data-error': f.name }),
        ),
      );
    }
    container.append(
      h('details', { class: 'group', open: first, 'data-group': group }, h('summary', {}, group), body),
    );
    first = false;
  }

  function read() {
    const params = {};
    const effective = {};
    const top = {};
    const errors = [];
    for (const f of all) {
      const input = inputs.get(f.name);
      const slot = container.querySelector(`[data-error="${CSS.escape(f.name)}"]`);
      const { value, error } = readField(f, input);
      input.setAttribute('aria-invalid', error ? 'true' : 'false');
      slot.textContent = error ? `${f.name}: ${error}` : '';
      if (error) {
        errors.push(`${f.name}: ${error}`);
        continue;
      }
      // A field the user edited is sent even at its default value: fields not sent are
      // the server's to fill (defaults, or the profile chosen from the data).
      const fallback = f.default === undefined ? null : f.default;
      const changed = input.dataset.touched === 'yes' || value !== fallback;
      if (f.top) {
        if (changed) top[f.name] = value;
        continue;
      }
      setPath(effective, f.path, value);
      if (changed) setPath(params, f.path, value);
    }
    return { params, effective, top, errors };
  }

  for (const input of inputs.values()) {
    const touch = () => {
      input.dataset.touched = 'yes';
    };
    input.addEventListener('input', touch);
    input.addEventListener('change', touch);
  }
  return { read, fields: all, inputs };
}

// Put ``values`` (nested like RunParams, e.g. a job's params) into the form's inputs.
export function applyValues(form, values, prefix = []) {
  for (const [key, value] of Object.entries(values || {})) {
    const path = [...prefix, key];
    if (value && typeof value === 'object') {
      applyValues(form, value, path);
      continue;
    }
    const input = form.inputs.get(path.join('.'));
    if (!input) continue;
    if (input.type === 'checkbox') input.checked = Boolean(value);
    else input.value = value === null ? '' : String(value);
  }
}
