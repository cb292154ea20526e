// hemirad's page: a client of the public API and nothing else. The settings form is built from
// GET /v1/settings (the server's own description of its settings and limits), jobs go to
// POST /v1/jobs, a job is followed through its Server-Sent Events, and every output it offers is
// found in its `links`. Every error the server gives is shown with its problem detail.

import { SceneView } from '/ui/view3d.js';

const $ = (id) => document.getElementById(id);

const FINAL = new Set(['converged', 'stopped', 'cancelled', 'failed']);
/** How often the job list is read again while the page is visible, ms. */
const LIST_EVERY_MS = 2000;
/** Least time between two loads of the baked scene while a job runs, ms (it can be megabytes). */
const SCENE_EVERY_MS = 1000;

// ------------------------------------------------------------------------------------------------
// Talking to the server.

/** An RFC 9457 problem from the server, or one of the page's own made the same way. */
class Problem extends Error {
  constructor(title, detail, extra = {}) {
    super(detail);
    this.title = title;
    this.detail = detail;
    Object.assign(this, extra);
  }
}

async function problemOf(res) {
  const type = res.headers.get('content-type') || '';
  if (type.startsWith('application/problem+json')) {
    try {
      const p = await res.json();
      return new Problem(p.title || res.statusText, p.detail || '', { status: p.status, type: p.type, setting: p.setting });
    } catch {
      // Fall through to the status line.
    }
  }
  return new Problem(res.statusText || 'Error', `the server answered ${res.status}`, { status: res.status });
}

/** fetch that turns any answer but 2xx into a thrown Problem. */
async function api(url, options = {}) {
  let res;
  try {
    res = await fetch(url, options);
  } catch (e) {
    throw new Problem('No answer', `the server could not be reached (${e.message})`);
  }
  if (!res.ok) throw await problemOf(res);
  return res;
}

function showProblem(e) {
  const box = $('problem');
  box.replaceChildren();
  const title = document.createElement('strong');
  title.textContent = e.title || 'Error';
  const detail = document.createElement('span');
  detail.className = 'detail';
  detail.textContent = e.detail || e.message || String(e);
  box.append(title, detail);
  box.hidden = false;
  if (e.setting) {
    $('settings').open = true;
    const field = $(`setting-${e.setting}`);
    if (field) field.focus();
  }
}

function clearProblem() {
  $('problem').hidden = true;
  $('problem').replaceChildren();
}

// ------------------------------------------------------------------------------------------------
// The settings form, generated from the server's schema.

let schema = null;

/**
 * A setting's bounds as the form uses them. A bound past what a JavaScript number holds exactly
 * (a 64-bit integer's whole range) is no bound a person meets, so it is left out.
 */
function boundsOf(p) {
  const exact = (v) => (v !== undefined && Math.abs(v) <= Number.MAX_SAFE_INTEGER ? v : undefined);
  return {
    lo: exact(p.minimum ?? p.exclusiveMinimum),
    hi: exact(p.maximum ?? p.exclusiveMaximum),
    openLo: p.exclusiveMinimum !== undefined,
    openHi: p.exclusiveMaximum !== undefined,
  };
}

function limitsText(p) {
  const { lo, hi, openLo, openHi } = boundsOf(p);
  if (lo === undefined && hi === undefined) return '';
  const open = openLo || lo === undefined ? '(' : '[';
  const close = openHi || hi === undefined ? ')' : ']';
  return `Range ${open}${lo ?? '−∞'}, ${hi ?? '∞'}${close}.`;
}

/** The help under a field: the setting's description, then its range. */
function helpText(p) {
  const description = (p.description || '').trim();
  const range = limitsText(p);
  if (!range) return description;
  return description ? `${description}${/[.!?]$/.test(description) ? '' : '.'} ${range}` : range;
}

function fieldFor(name, p) {
  const wrap = document.createElement('div');
  wrap.className = 'field';
  const id = `setting-${name}`;
  const label = document.createElement('label');
  label.htmlFor = id;
  const help = document.createElement('span');
  help.className = 'help';
  help.id = `${id}-help`;
  help.textContent = helpText(p);
  let input;
  if (p.type === 'boolean') {
    wrap.classList.add('flag');
    input = document.createElement('input');
    input.type = 'checkbox';
    input.checked = p.default === true;
    label.append(input, document.createTextNode(name));
  } else if (Array.isArray(p.enum)) {
    input = document.createElement('select');
    // A choice without a default follows from other settings or the scene: its first option is
    // to leave it so, sent as nothing.
    const options = p.default === undefined ? ['', ...p.enum] : p.enum;
    for (const v of options) {
      const o = document.createElement('option');
      o.value = v;
      o.textContent = v || 'automatic';
      input.append(o);
    }
    input.value = p.default ?? '';
    label.textContent = name;
  } else {
    input = document.createElement('input');
    if (p.type === 'integer' || p.type === 'number') {
      input.type = 'number';
      input.inputMode = p.type === 'integer' ? 'numeric' : 'decimal';
      input.step = p.multipleOf ? String(p.multipleOf) : p.type === 'integer' ? '1' : 'any';
      const { lo, hi } = boundsOf(p);
      if (lo !== undefined) input.min = String(lo);
      if (hi !== undefined) input.max = String(hi);
    } else {
      input.type = 'text';
    }
    input.value = p.default === undefined ? '' : String(p.default);
    if (p.default === undefined) input.placeholder = 'automatic';
    label.textContent = name;
  }
  input.id = id;
  input.name = name;
  input.setAttribute('aria-describedby', help.id);
  if (p.type === 'boolean') wrap.append(label, help);
  else wrap.append(label, input, help);
  return wrap;
}

function resetSettings() {
  if (!schema) return;
  for (const [name, p] of Object.entries(schema.properties)) {
    const el = $(`setting-${name}`);
    if (p.type === 'boolean') el.checked = p.default === true;
    else el.value = p.default === undefined ? '' : String(p.default);
  }
}

async function loadSettings() {
  try {
    const res = await api('/v1/settings');
    schema = await res.json();
  } catch (e) {
    $('settings-hint').textContent = 'The settings could not be read; jobs get the defaults.';
    showProblem(e);
    return;
  }
  const fields = $('settings-fields');
  fields.replaceChildren(...Object.entries(schema.properties).map(([name, p]) => fieldFor(name, p)));
  $('settings-hint').textContent = 'Defaults and limits are this server\u2019s; only changed settings are sent.';
}

/** The query string of the settings that differ from their defaults. */
function settingsQuery() {
  const q = new URLSearchParams();
  if (!schema) return q;
  for (const [name, p] of Object.entries(schema.properties)) {
    const el = $(`setting-${name}`);
    const value = p.type === 'boolean' ? String(el.checked) : el.value.trim();
    const unchanged = p.default === undefined ? value === '' : value === String(p.default);
    if (!unchanged) q.append(name, value);
  }
  return q;
}

/** Whether every field is within the limits the browser can check; shows the first that is not. */
function settingsValid() {
  for (const el of $('settings-fields').querySelectorAll('input, select')) {
    if (!el.checkValidity()) {
      $('settings').open = true;
      el.reportValidity();
      return false;
    }
  }
  return true;
}

// ------------------------------------------------------------------------------------------------
// Choosing a scene: files, a folder, a drop, or the built-in Cornell box.

/** {scene: {file, path}, files: [{file, path}]} or {cornell: true}; null before a choice. */
let chosen = null;

const SCENE_FILE = /\.(gltf|glb)$/i;

function setChosen(c, text) {
  chosen = c;
  $('chosen').textContent = text;
}

function choose(entries) {
  clearProblem();
  const scenes = entries.filter((e) => SCENE_FILE.test(e.path));
  if (scenes.length !== 1) {
    setChosen(null, 'No scene chosen.');
    const what = scenes.length === 0 ? 'none of the chosen files is a .gltf or .glb'
      : `${scenes.length} scenes were chosen (${scenes.map((s) => s.path).join(', ')}); choose one`;
    showProblem(new Problem('Choose one scene', what));
    return;
  }
  const [scene] = scenes;
  const others = entries.filter((e) => e !== scene);
  const extra = others.length ? ` and ${others.length} other file${others.length === 1 ? '' : 's'}` : '';
  setChosen({ scene, files: others }, `${scene.path}${extra}`);
}

/** The path below a chosen folder's own name (the server sees paths relative to the scene). */
function belowTop(path) {
  const i = path.indexOf('/');
  return i < 0 ? path : path.slice(i + 1);
}

/** Every file under a dropped entry, with its path from the drop. */
async function filesOf(entry, prefix = '') {
  if (entry.isFile) {
    const file = await new Promise((ok, fail) => entry.file(ok, fail));
    return [{ file, path: prefix + entry.name }];
  }
  const reader = entry.createReader();
  const children = [];
  for (;;) {
    const batch = await new Promise((ok, fail) => reader.readEntries(ok, fail));
    if (batch.length === 0) break;
    children.push(...batch);
  }
  const nested = await Promise.all(children.map((c) => filesOf(c, `${prefix}${entry.name}/`)));
  return nested.flat();
}

async function dropped(ev) {
  const items = Array.from(ev.dataTransfer.items || []).map((i) => i.webkitGetAsEntry && i.webkitGetAsEntry());
  if (items.length && items.every(Boolean)) {
    const all = (await Promise.all(items.map((e) => filesOf(e)))).flat();
    // A single dropped folder: paths below it, as from the folder picker.
    const oneFolder = items.length === 1 && items[0].isDirectory;
    choose(all.map((e) => ({ file: e.file, path: oneFolder ? belowTop(e.path) : e.path })));
  } else {
    choose(Array.from(ev.dataTransfer.files).map((file) => ({ file, path: file.name })));
  }
}

function folderOf(path) {
  const i = path.lastIndexOf('/');
  return i < 0 ? '' : path.slice(0, i + 1);
}

/** The relative URIs a .gltf names (buffers and images), as written. */
async function referencedUris(file) {
  try {
    const doc = JSON.parse(await file.text());
    const uris = [...(doc.buffers || []), ...(doc.images || [])].map((x) => x && x.uri).filter((u) => typeof u === 'string');
    return uris.filter((u) => !/^data:/i.test(u));
  } catch {
    // Not JSON: the server says why when it gets the file.
    return [];
  }
}

function decodedPath(uri) {
  const path = uri.split(/[?#]/)[0];
  try {
    return decodeURIComponent(path);
  } catch {
    return path;
  }
}

/** The multipart body of a submission: the scene and each file it names that was chosen. */
async function submission() {
  const body = new FormData();
  if (chosen.cornell) {
    const res = await api('/ui/cornell.gltf');
    body.append('scene', await res.blob(), 'cornell.gltf');
    return body;
  }
  const { scene, files } = chosen;
  body.append('scene', scene.file, scene.path.slice(folderOf(scene.path).length));
  if (/\.gltf$/i.test(scene.path)) {
    const base = folderOf(scene.path);
    const byPath = new Map(files.map((f) => [f.path, f.file]));
    for (const uri of new Set(await referencedUris(scene.file))) {
      const file = byPath.get(base + decodedPath(uri));
      // The part's filename is the URI as the scene writes it; the server matches the two. A file
      // that was not chosen is left out, and the server names it.
      if (file) body.append('file', file, uri);
    }
  }
  return body;
}

async function submit(ev) {
  ev.preventDefault();
  clearProblem();
  if (!chosen) {
    showProblem(new Problem('No scene', 'choose files, a folder or the Cornell box first'));
    return;
  }
  if (!settingsValid()) return;
  const button = $('render');
  button.disabled = true;
  button.textContent = 'Uploading…';
  try {
    const body = await submission();
    const q = settingsQuery().toString();
    const res = await api(`/v1/jobs${q ? `?${q}` : ''}`, { method: 'POST', body });
    const job = await res.json();
    follow(job);
    refreshJobs();
  } catch (e) {
    showProblem(e);
  } finally {
    button.disabled = false;
    button.textContent = 'Render';
  }
}

// ------------------------------------------------------------------------------------------------
// The job list.

let listed = '';

function shortId(id) {
  return id.slice(-8);
}

async function refreshJobs() {
  let jobs;
  try {
    jobs = (await (await api('/v1/jobs?limit=50')).json()).jobs;
  } catch (e) {
    showProblem(e);
    return;
  }
  const selected = current ? current.id : '';
  const signature = JSON.stringify([selected, jobs.map((j) => [j.id, j.state])]);
  if (signature === listed) return;
  listed = signature;
  const focused = document.activeElement && document.activeElement.dataset ? document.activeElement.dataset.job : undefined;
  const items = jobs.map((j) => {
    const li = document.createElement('li');
    const b = document.createElement('button');
    b.type = 'button';
    b.dataset.job = j.id;
    b.setAttribute('aria-current', String(j.id === selected));
    const name = document.createElement('span');
    name.className = 'name';
    name.textContent = `${j.scene.file} · ${shortId(j.id)}`;
    const state = document.createElement('span');
    state.className = `state ${j.state}`;
    state.textContent = j.state;
    b.append(name, state);
    b.addEventListener('click', () => follow(j));
    li.append(b);
    return li;
  });
  $('job-list').replaceChildren(...items);
  $('jobs-empty').hidden = jobs.length > 0;
  if (focused) {
    const again = $('job-list').querySelector(`button[data-job="${focused}"]`);
    if (again) again.focus();
  }
}

// ------------------------------------------------------------------------------------------------
// The live view of one job.

/** The job followed: {id, job, events, shown (snapshot on screen), ...}; null when none. */
let current = null;
let sceneView = null;

function seconds(s) {
  if (!Number.isFinite(s)) return '—';
  if (s < 60) return `${s.toFixed(1)} s`;
  const m = Math.floor(s / 60);
  return `${m} min ${Math.round(s - 60 * m)} s`;
}

/**
 * Progress as a fraction, and an estimate of the seconds left. Progressive refinement's unshot
 * power falls roughly exponentially with time, so log(unshot) is extrapolated to log(threshold);
 * the time limit and the shot limit cap the estimate.
 */
function outlook(job) {
  const p = job.progress;
  const s = job.settings;
  if (FINAL.has(job.state)) return { done: 1, left: 0 };
  const u = p.unshot_fraction;
  const goal = Math.log(s.threshold);
  let done = u > 0 && u < 1 ? Math.min(1, Math.log(u) / goal) : 0;
  let left = Infinity;
  if (done > 0 && p.elapsed_seconds > 0) left = p.elapsed_seconds * (1 / done - 1);
  if (s.time_limit) left = Math.min(left, Math.max(0, s.time_limit - p.elapsed_seconds));
  if (s.max_shots && p.shots > 0) {
    left = Math.min(left, p.elapsed_seconds * (s.max_shots / p.shots - 1));
    done = Math.max(done, p.shots / s.max_shots);
  }
  return { done: Math.max(0, Math.min(1, done)), left };
}

function showJob() {
  const job = current.job;
  const p = job.progress;
  $('live-title').textContent = `${job.scene.file} · ${shortId(job.id)}`;
  $('job-state').textContent = job.state;
  $('job-scene').textContent = `${p.elements.toLocaleString()} elements · ${job.scene.width}×${job.scene.height} px`;
  const { done, left } = outlook(job);
  $('progress').value = done;
  $('progress').setAttribute('aria-valuetext', `${Math.round(100 * done)} percent`);
  $('stat-shots').textContent = p.shots.toLocaleString();
  $('stat-unshot').textContent = `${(100 * p.unshot_fraction).toPrecision(3)} %`;
  $('stat-elapsed').textContent = seconds(p.elapsed_seconds);
  $('stat-left').textContent = job.state === 'queued' ? 'waiting for a worker' : seconds(left);
  const reason = job.reason || (job.stop_reason && job.stop_reason !== 'converged' ? `stopped: ${job.stop_reason}` : '');
  $('job-reason').hidden = !reason;
  $('job-reason').textContent = reason;
  $('cancel').disabled = FINAL.has(job.state);
  $('delete').disabled = false;
  document.querySelector('#scene-canvas').style.aspectRatio = `${job.scene.width} / ${job.scene.height}`;
  $('snapshot').style.aspectRatio = `${job.scene.width} / ${job.scene.height}`;
}

/** A download per output link (PNG, EXR, report, and the baked scene where the server has it). */
function showDownloads(job) {
  const skip = new Set(['self', 'events', 'cancel']);
  const links = Object.entries(job.links).filter(([name]) => !skip.has(name));
  $('downloads').replaceChildren(...links.map(([, href]) => {
    const a = document.createElement('a');
    const file = href.slice(href.lastIndexOf('/') + 1);
    a.href = href;
    a.download = `${shortId(job.id)}-${file}`;
    a.textContent = file;
    return a;
  }));
}

function sceneUrl(job) {
  // The documented route of the baked scene; its link, once the server lists one, names the same.
  const link = Object.values(job.links).find((href) => href.endsWith('/scene.glb'));
  return link || `${job.links.self}/scene.glb`;
}

/** Loads the latest snapshot image: one request at a time, the newest snapshot wins. */
async function refreshImage(c) {
  if (c.imageBusy) {
    c.imageAgain = true;
    return;
  }
  c.imageBusy = true;
  try {
    do {
      c.imageAgain = false;
      const version = c.job.progress.snapshot;
      let blob;
      try {
        blob = await (await api(c.job.links.image_png, { cache: 'no-cache' })).blob();
      } catch (e) {
        if (c === current) $('image-note').textContent = `${e.title}: ${e.detail}`;
        return;
      }
      if (c !== current) return;
      const img = $('snapshot');
      const old = img.src;
      img.src = URL.createObjectURL(blob);
      img.hidden = false;
      $('image-note').hidden = true;
      if (old.startsWith('blob:')) URL.revokeObjectURL(old);
      await img.decode().catch(() => {});
      // Which snapshot is on screen (the browser test waits for the final one).
      img.dataset.snapshot = String(version);
    } while (c.imageAgain && c === current);
  } finally {
    c.imageBusy = false;
  }
}

/** Loads the baked scene, as often as SCENE_EVERY_MS allows while the job runs. */
async function refreshScene(c) {
  if (!sceneView) return;
  if (c.sceneBusy) {
    c.sceneAgain = true;
    return;
  }
  c.sceneBusy = true;
  try {
    do {
      c.sceneAgain = false;
      const wait = c.sceneAt + SCENE_EVERY_MS - performance.now();
      if (wait > 0 && !FINAL.has(c.job.state)) await new Promise((ok) => setTimeout(ok, wait));
      if (c !== current) return;
      c.sceneAt = performance.now();
      try {
        await sceneView.show(sceneUrl(c.job), c.id, c.job.progress.snapshot);
      } catch (e) {
        if (c === current) sceneView.message(`${e.title || 'Error'}: ${e.detail || e.message}`);
        return;
      }
    } while (c.sceneAgain && c === current);
  } finally {
    c.sceneBusy = false;
  }
}

function newSnapshot(c) {
  if (c.job.progress.snapshot > c.shown) {
    c.shown = c.job.progress.snapshot;
    refreshImage(c);
    refreshScene(c);
  }
}

function onJob(c, job) {
  if (c !== current) return;
  c.job = job;
  showJob();
  showDownloads(job);
  newSnapshot(c);
  if (FINAL.has(job.state)) {
    if (c.events) c.events.close();
    refreshJobs();
  }
}

function onProgress(c, p) {
  if (c !== current || !c.job) return;
  const { state, ...progress } = p;
  c.job = { ...c.job, state, progress };
  showJob();
  newSnapshot(c);
}

function unfollow() {
  if (current && current.events) current.events.close();
  current = null;
  const img = $('snapshot');
  if (img.src.startsWith('blob:')) URL.revokeObjectURL(img.src);
  img.removeAttribute('src');
  delete img.dataset.snapshot;
  img.hidden = true;
  $('image-note').hidden = false;
  $('image-note').textContent = 'The snapshot appears here.';
  if (sceneView) sceneView.clear('The baked scene appears here.');
  $('live-title').textContent = 'No job selected';
  for (const id of ['job-state', 'stat-shots', 'stat-unshot', 'stat-elapsed', 'stat-left']) $(id).textContent = '—';
  $('job-scene').textContent = '';
  $('job-reason').hidden = true;
  $('progress').value = 0;
  $('cancel').disabled = true;
  $('delete').disabled = true;
  $('downloads').replaceChildren();
}

/** Shows `job` and follows its events until it is final. */
function follow(job) {
  unfollow();
  const c = { id: job.id, job, shown: 0, sceneAt: -Infinity, events: null };
  current = c;
  onJob(c, job);
  refreshJobs();
  if (FINAL.has(job.state)) return;
  const events = new EventSource(`${job.links.events}`);
  c.events = events;
  events.addEventListener('state', (e) => onJob(c, JSON.parse(e.data)));
  events.addEventListener('progress', (e) => onProgress(c, JSON.parse(e.data)));
  events.addEventListener('error', async () => {
    if (events.readyState !== EventSource.CLOSED || c !== current) return;
    // The stream was refused (the job is gone, say): the job's own answer says why.
    try {
      onJob(c, await (await api(job.links.self)).json());
    } catch (e) {
      showProblem(e);
    }
  });
}

async function cancel() {
  if (!current) return;
  const c = current;
  try {
    onJob(c, await (await api(c.job.links.cancel, { method: 'POST' })).json());
  } catch (e) {
    showProblem(e);
  }
}

async function remove() {
  if (!current) return;
  try {
    await api(current.job.links.self, { method: 'DELETE' });
    unfollow();
    refreshJobs();
  } catch (e) {
    showProblem(e);
  }
}

// ------------------------------------------------------------------------------------------------
// Wiring.

function start() {
  $('job-form').addEventListener('submit', submit);
  // Each pick is a new choice: the input is emptied once read, so picking the same file again is
  // a change too and a later pick does not add to an earlier one.
  const picked = (pathOf) => (e) => {
    choose(Array.from(e.target.files).map((file) => ({ file, path: pathOf(file) })));
    e.target.value = '';
  };
  $('file-input').addEventListener('change', picked((file) => file.name));
  $('folder-input').addEventListener('change', picked((file) => belowTop(file.webkitRelativePath || file.name)));
  $('cornell').addEventListener('click', () => {
    clearProblem();
    setChosen({ cornell: true }, 'The built-in Cornell box.');
  });
  $('reset-settings').addEventListener('click', resetSettings);
  $('cancel').addEventListener('click', cancel);
  $('delete').addEventListener('click', remove);
  const drop = $('drop');
  drop.addEventListener('dragover', (e) => {
    e.preventDefault();
    drop.classList.add('over');
  });
  drop.addEventListener('dragleave', () => drop.classList.remove('over'));
  drop.addEventListener('drop', (e) => {
    e.preventDefault();
    drop.classList.remove('over');
    dropped(e).catch(showProblem);
  });
  sceneView = SceneView.create($('scene-canvas'), $('scene-note'));
  loadSettings();
  refreshJobs();
  setInterval(() => {
    if (document.visibilityState === 'visible') refreshJobs();
  }, LIST_EVERY_MS);
}

start();
