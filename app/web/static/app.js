// sparseshape page: library (upload, browse, filter, delete) and search (query + match viewers, heat map, ranked grid).
// Plain ES module; three.js is vendored next to the page (see index.html's import map), nothing is fetched from a CDN.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const $ = (selector, root = document) => root.querySelector(selector);
const POLL_ACTIVE_MS = 1200;   // while something is queued/processing or a thumbnail is pending
const POLL_IDLE_MS = 8000;
const PAGE_SIZE = 60;
const MESH_COLOR = '#7c7cf8';
const EXCLUDED_COLOR = '#8a8c96';
// ColorBrewer RdYlBu reversed, five stops (sRGB): blue = well explained, red = poorly; colour-blind safe, and light
// enough in the middle to keep the shading readable on the dark stage.
const HEAT = [[44, 123, 182], [171, 217, 233], [255, 255, 191], [253, 174, 97], [215, 25, 28]];

// ---------------------------------------------------------------- API -----------------------------------------------

class ApiError extends Error {
  constructor(status, error, detail) {
    super(detail || error);
    this.status = status;
    this.error = error;
    this.detail = detail;
  }
}

// An API key, when the service has keys: kept in this browser, sent on every request.
const KEY_STORAGE = 'sparseshape.apiKey';
let apiKey = '';
try { apiKey = localStorage.getItem(KEY_STORAGE) || ''; } catch (err) { apiKey = ''; }

function authHeaders() {
  return apiKey ? { Authorization: `Bearer ${apiKey}` } : {};
}

async function api(path, options = {}) {
  let response;
  try {
    response = await fetch(path, { ...options, headers: { Accept: 'application/json', ...authHeaders(), ...(options.headers || {}) } });
  } catch (cause) {
    throw new ApiError(0, 'NetworkError', `Cannot reach the sparseshape service at ${location.origin}. Is the server running?`);
  }
  if (response.status === 204) return null;
  const type = response.headers.get('content-type') || '';
  const body = type.includes('json') ? await response.json().catch(() => null) : null;
  if (!response.ok) {
    let detail = body && body.detail !== undefined ? body.detail : (body ? '' : await response.text().catch(() => ''));
    if (Array.isArray(detail)) detail = detail.map((d) => (d && d.msg ? `${(d.loc || []).filter((p) => p !== 'body').join('.')}: ${d.msg}` : String(d))).join('; ');
    else if (detail && typeof detail !== 'string') detail = JSON.stringify(detail);
    throw new ApiError(response.status, (body && body.error) || response.statusText || 'Error', String(detail || '').slice(0, 600));
  }
  return body;
}

// POST a form with upload progress (fetch has none): resolves with the JSON body, rejects with ApiError.
function postWithProgress(path, form, onProgress) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open('POST', path);
    xhr.setRequestHeader('Accept', 'application/json');
    if (apiKey) xhr.setRequestHeader('Authorization', `Bearer ${apiKey}`);
    xhr.responseType = 'text';
    xhr.upload.onprogress = (event) => { if (event.lengthComputable) onProgress(event.loaded / event.total); };
    xhr.onerror = () => reject(new ApiError(0, 'NetworkError', `Cannot reach the sparseshape service at ${location.origin}. Is the server running?`));
    xhr.onload = () => {
      let body = null;
      try { body = JSON.parse(xhr.responseText); } catch (err) { body = null; }
      if (xhr.status >= 200 && xhr.status < 300) { resolve(body); return; }
      let detail = body && body.detail !== undefined ? body.detail : xhr.responseText;
      if (detail && typeof detail !== 'string') detail = JSON.stringify(detail);
      reject(new ApiError(xhr.status, (body && body.error) || xhr.statusText || 'Error', String(detail || '').slice(0, 600)));
    };
    xhr.send(form);
  });
}

// An API error in words a person can act on: a title from the status, the API's own detail underneath.
function describeError(err) {
  if (!(err instanceof ApiError)) return { title: 'Something went wrong', text: String(err && err.message || err) };
  const titles = {
    0: 'The service is unreachable',
    400: 'The request was not accepted',
    401: 'An API key is required',
    403: 'This API key may not do that',
    404: 'Not found',
    409: 'Conflict',
    413: 'The file is too large',
    415: 'This file format is not supported',
    422: 'The mesh could not be used',
    429: 'Too many requests — try again in a moment',
    503: 'The service is not ready yet',
  };
  const title = titles[err.status] || (err.status >= 500 ? 'The server ran into a problem' : `Request failed (${err.status})`);
  let text = err.detail || (err.error && err.error !== title ? err.error : '');
  if (err.status === 401 || err.status === 403) text = `${text ? `${text}. ` : ''}Set the key with the key button at the top right.`;
  return { title, text };
}

// ---------------------------------------------------------------- little helpers -------------------------------------

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (key === 'class') node.className = value;
    else if (key === 'text') node.textContent = value;
    else node.setAttribute(key, value);
  }
  for (const child of children) node.append(child);
  return node;
}

// Entrance animation for new cards only (a view switching back from display:none must not replay it).
function enter(node) {
  node.classList.add('enter');
  node.addEventListener('animationend', () => node.classList.remove('enter'), { once: true });
}

function toast(title, text = '', kind = 'error', ms = 7000) {
  const node = el('div', { class: `toast ${kind}`, role: kind === 'error' ? 'alert' : 'status' },
    el('strong', { text: title }), el('button', { 'aria-label': 'Dismiss', text: '×' }));
  if (text) node.append(el('p', { text }));
  node.querySelector('button').onclick = () => node.remove();
  $('#toasts').append(node);
  setTimeout(() => node.remove(), ms);
}

function showError(err, context = '') {
  const { title, text } = describeError(err);
  toast(context ? `${context}: ${title.charAt(0).toLowerCase()}${title.slice(1)}` : title, text);
}

const fmtInt = (n) => (n == null ? '–' : Number(n).toLocaleString('en-US'));
function fmtDistance(d) {
  if (d == null || !Number.isFinite(d)) return '–';
  if (d === 0) return '0';
  return Math.abs(d) < 1e-3 || Math.abs(d) >= 1e4 ? d.toExponential(2) : d.toFixed(4);
}
const fmtMs = (ms) => (ms == null ? '–' : ms >= 1000 ? `${(ms / 1000).toFixed(2)} s` : ms < 10 ? `${ms.toFixed(1)} ms` : `${Math.round(ms)} ms`);

function heat(t) {
  const x = Math.min(1, Math.max(0, t)) * (HEAT.length - 1);
  const i = Math.min(HEAT.length - 2, Math.floor(x));
  const f = x - i;
  return HEAT[i].map((c, k) => (c + (HEAT[i + 1][k] - c) * f) / 255);
}

function quantile(sorted, q) {
  if (!sorted.length) return 0;
  const pos = (sorted.length - 1) * q;
  const lo = Math.floor(pos);
  const hi = Math.min(sorted.length - 1, lo + 1);
  return sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo);
}

// ---------------------------------------------------------------- 3D viewer ------------------------------------------

// One WebGL stage: a mesh, orbit controls, render on demand (no animation loop, so idle pages cost nothing).
class Viewer {
  constructor(container) {
    this.container = container;
    this.mesh = null;
    this.peers = [];
    this.failed = false;
  }

  ensure() {
    if (this.renderer || this.failed) return !this.failed;
    try {
      this.renderer = new THREE.WebGLRenderer({ antialias: true, alpha: true, preserveDrawingBuffer: true });
    } catch (err) {
      this.failed = true;
      this.container.append(el('div', { class: 'viewer-placeholder', text: '3D preview unavailable: this browser has WebGL turned off.' }));
      return false;
    }
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.outputColorSpace = THREE.SRGBColorSpace;
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(35, 1, 0.01, 1000);
    this.scene.add(new THREE.HemisphereLight(0xe8e8ff, 0x30304a, 1.6));
    const key = new THREE.DirectionalLight(0xffffff, 2.2);
    key.position.set(-0.6, 1.0, 1.2);
    this.camera.add(key); // the key light follows the camera so the lit side always faces the viewer
    const rim = new THREE.DirectionalLight(0x9d8cff, 1.1);
    rim.position.set(1.0, 0.2, -1.0);
    this.camera.add(rim);
    this.scene.add(this.camera);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.enableDamping = false;
    this.controls.addEventListener('change', () => { this.render(); this.syncPeers(); });
    this.container.append(this.renderer.domElement);
    new ResizeObserver(() => this.resize()).observe(this.container);
    this.resize();
    return true;
  }

  resize() {
    if (!this.renderer) return;
    const { clientWidth: w, clientHeight: h } = this.container;
    if (!w || !h) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  // vertices [[x,y,z]...], faces [[i,j,k]...], colors Float32Array (linear RGB per vertex) or null.
  show(vertices, faces, colors = null) {
    if (!this.ensure()) return;
    if (this.mesh) {
      this.scene.remove(this.mesh);
      this.mesh.geometry.dispose();
      this.mesh.material.dispose();
    }
    const positions = new Float32Array(vertices.length * 3);
    vertices.forEach((v, i) => { positions[3 * i] = v[0]; positions[3 * i + 1] = v[1]; positions[3 * i + 2] = v[2]; });
    const index = new Uint32Array(faces.length * 3);
    faces.forEach((f, i) => { index[3 * i] = f[0]; index[3 * i + 1] = f[1]; index[3 * i + 2] = f[2]; });
    const geometry = new THREE.BufferGeometry();
    geometry.setAttribute('position', new THREE.BufferAttribute(positions, 3));
    geometry.setIndex(new THREE.BufferAttribute(index, 1));
    geometry.computeVertexNormals();
    geometry.computeBoundingSphere();
    const material = new THREE.MeshStandardMaterial({
      color: colors ? 0xffffff : new THREE.Color(MESH_COLOR),
      vertexColors: Boolean(colors),
      roughness: 0.55,
      metalness: 0.05,
      side: THREE.DoubleSide,
    });
    if (colors) geometry.setAttribute('color', new THREE.BufferAttribute(colors, 3));
    this.mesh = new THREE.Mesh(geometry, material);
    this.scene.add(this.mesh);
    const keepView = this.hasView && this.sameMesh(vertices.length, faces.length);
    this.meshSize = [vertices.length, faces.length];
    if (!keepView) this.resetView();
    this.container.dataset.rendered = '1';
    this.container.dataset.heat = colors ? '1' : '0';
    this.render();
  }

  sameMesh(nv, nf) { return this.meshSize && this.meshSize[0] === nv && this.meshSize[1] === nf; }

  // The same three-quarter view as the server's thumbnails: from the front right, a little above (y up).
  resetView() {
    if (!this.mesh) return;
    const { center, radius } = this.mesh.geometry.boundingSphere;
    const azimuth = THREE.MathUtils.degToRad(35);
    const elevation = THREE.MathUtils.degToRad(22);
    const direction = new THREE.Vector3(Math.sin(azimuth) * Math.cos(elevation), Math.sin(elevation), Math.cos(azimuth) * Math.cos(elevation));
    const distance = (radius || 1) / Math.sin(THREE.MathUtils.degToRad(this.camera.fov / 2)) * 1.08;
    this.camera.near = distance / 100;
    this.camera.far = distance * 100;
    this.camera.updateProjectionMatrix();
    this.camera.position.copy(center).addScaledVector(direction, distance);
    this.controls.target.copy(center);
    this.controls.update();
    this.hasView = true;
    this.render();
  }

  // Linked views: turning one stage turns the other the same way (each keeps its own zoom and centre).
  syncPeers() {
    if (this.syncing) return;
    const offset = this.camera.position.clone().sub(this.controls.target).normalize();
    for (const peer of this.peers) {
      if (!peer.mesh || !peer.controls) continue;
      peer.syncing = true;
      const distance = peer.camera.position.distanceTo(peer.controls.target);
      peer.camera.position.copy(peer.controls.target).addScaledVector(offset, distance);
      peer.camera.up.copy(this.camera.up);
      peer.controls.update();
      peer.syncing = false;
    }
  }

  render() {
    if (this.renderer) this.renderer.render(this.scene, this.camera);
  }

  clear() {
    if (this.mesh) {
      this.scene.remove(this.mesh);
      this.mesh.geometry.dispose();
      this.mesh.material.dispose();
      this.mesh = null;
      this.meshSize = null;
      this.hasView = false;
      this.render();
    }
    delete this.container.dataset.rendered;
    delete this.container.dataset.heat;
  }

  setLoading(text) {
    let badge = this.container.querySelector('.loading');
    if (!text) { badge?.remove(); return; }
    if (!badge) {
      badge = el('div', { class: 'loading' }, el('span', { class: 'spinner' }), el('span'));
      this.container.append(badge);
    }
    badge.lastChild.textContent = text;
  }
}

// Per-vertex reconstruction error -> linear RGB colours; null (excluded vertices) -> grey. Returns the scale used.
function heatColors(errors) {
  const finite = errors.filter((e) => e != null && Number.isFinite(e)).sort((a, b) => a - b);
  const lo = finite.length ? finite[0] : 0;
  // The 98th percentile caps the scale so a few outliers do not wash the rest out.
  let hi = quantile(finite, 0.98);
  if (!(hi > lo)) hi = lo + 1e-12;
  const colors = new Float32Array(errors.length * 3);
  const color = new THREE.Color();
  const grey = new THREE.Color(EXCLUDED_COLOR);
  errors.forEach((e, i) => {
    if (e == null || !Number.isFinite(e)) color.copy(grey);
    else color.setRGB(...heat((e - lo) / (hi - lo)), THREE.SRGBColorSpace);
    colors[3 * i] = color.r; colors[3 * i + 1] = color.g; colors[3 * i + 2] = color.b;
  });
  return { colors, lo, hi, clipped: finite.length > 0 && finite[finite.length - 1] > hi, excluded: errors.length - finite.length };
}

// ---------------------------------------------------------------- state ----------------------------------------------

const state = {
  view: 'library',
  shapes: new Map(),       // id -> record, in the order the API listed them
  records: new Map(),      // id -> record of a match outside the library listing (for its title)
  nextCursor: null,
  filter: { label: '', status: '' },
  labels: new Set(),
  pendingUploads: 0,
  pollTimer: null,
  query: null,             // { file, name } for a dropped file, or { shapeId, name } for "similar"
  result: null,
  selected: null,          // shape id of the match shown on the right
  searchToken: 0,
  selectToken: 0,
};

const viewers = {};

// ---------------------------------------------------------------- routing --------------------------------------------

function route() {
  const view = location.hash === '#search' ? 'search' : 'library';
  state.view = view;
  document.querySelectorAll('.view').forEach((s) => { s.hidden = s.dataset.view !== view; });
  document.querySelectorAll('.tab').forEach((t) => {
    t.classList.toggle('active', t.dataset.view === view);
    t.setAttribute('aria-selected', String(t.dataset.view === view));
  });
  if (view === 'search') { viewers.query.resize(); viewers.match.resize(); }
  if (view === 'library') schedulePoll(0);
}

// ---------------------------------------------------------------- health & labels ------------------------------------

async function checkHealth() {
  const node = $('#health');
  try {
    await api('/healthz');
    node.className = 'health ok';
    node.querySelector('.health-text').textContent = 'service up';
  } catch (err) {
    node.className = 'health bad';
    node.querySelector('.health-text').textContent = err.status === 0 ? 'service unreachable' : `service error ${err.status}`;
  }
}

async function loadLabels() {
  try {
    const body = await api('/v1/labels');
    const list = Array.isArray(body) ? body : (body && (body.labels || body.items)) || [];
    for (const item of list) {
      const name = typeof item === 'string' ? item : item && (item.label ?? item.name);
      if (name) state.labels.add(name);
    }
  } catch (err) { /* labels are a convenience; the library listing still shows them */ }
  renderLabelOptions();
}

function renderLabelOptions() {
  const labels = [...state.labels].sort((a, b) => a.localeCompare(b));
  for (const [selector, allText] of [['#filter-label', 'All labels'], ['#search-label', 'Any label']]) {
    const select = $(selector);
    const current = select.value;
    select.replaceChildren(el('option', { value: '', text: allText }), ...labels.map((l) => el('option', { value: l, text: l })));
    select.value = labels.includes(current) ? current : '';
  }
  $('#label-options').replaceChildren(...labels.map((l) => el('option', { value: l })));
}

// ---------------------------------------------------------------- library --------------------------------------------

function listUrl(cursor) {
  const params = new URLSearchParams({ limit: String(PAGE_SIZE) });
  if (state.filter.label) params.set('label', state.filter.label);
  if (state.filter.status) params.set('status', state.filter.status);
  if (cursor) params.set('cursor', cursor);
  return `/v1/shapes?${params}`;
}

let listing = false;
async function refreshLibrary({ append = false } = {}) {
  if (listing) return;
  listing = true;
  try {
    const body = await api(listUrl(append ? state.nextCursor : null));
    const items = body.items || [];
    if (!append) {
      // Keep what was loaded beyond the first page; refresh the first page in place.
      const extra = [...state.shapes.values()].slice(PAGE_SIZE);
      state.shapes = new Map(items.map((s) => [String(s.id), s]));
      if (state.loadedMore) for (const s of extra) if (!state.shapes.has(String(s.id)) && matchesFilter(s)) state.shapes.set(String(s.id), s);
      if (!state.loadedMore) state.nextCursor = body.next_cursor || null;
    } else {
      for (const s of items) state.shapes.set(String(s.id), s);
      state.nextCursor = body.next_cursor || null;
      state.loadedMore = true;
    }
    let newLabel = false;
    for (const s of items) if (s.label && !state.labels.has(s.label)) { state.labels.add(s.label); newLabel = true; }
    if (newLabel) renderLabelOptions();
    renderLibrary();
    $('#health').className = 'health ok';
    $('#health .health-text').textContent = 'service up';
  } catch (err) {
    if (err.status === 0) {
      $('#health').className = 'health bad';
      $('#health .health-text').textContent = 'service unreachable';
    } else if (!state.libraryErrorShown) {
      state.libraryErrorShown = true;
      showError(err, 'Could not list the library');
    }
  } finally {
    listing = false;
  }
}

function matchesFilter(s) {
  return (!state.filter.label || s.label === state.filter.label) && (!state.filter.status || s.status === state.filter.status);
}

function renderLibrary() {
  const grid = $('#library-grid');
  const existing = new Map([...grid.children].map((c) => [c.dataset.id, c]));
  const cards = [];
  for (const shape of state.shapes.values()) {
    const card = existing.get(String(shape.id)) || createShapeCard(shape);
    updateShapeCard(card, shape);
    existing.delete(String(shape.id));
    cards.push(card);
  }
  for (const stale of existing.values()) stale.remove();
  cards.forEach((card, i) => { if (grid.children[i] !== card) grid.insertBefore(card, grid.children[i] || null); });
  const filtered = state.filter.label || state.filter.status;
  $('#library-empty').hidden = cards.length > 0;
  $('#library-empty .empty-title').textContent = filtered ? 'Nothing matches these filters' : 'No shapes yet';
  $('#library-more').hidden = !state.nextCursor;
  const counts = {};
  for (const s of state.shapes.values()) counts[s.status] = (counts[s.status] || 0) + 1;
  const parts = Object.entries(counts).map(([k, v]) => `${v} ${k}`);
  $('#library-count').textContent = cards.length ? `${cards.length}${state.nextCursor ? '+' : ''} shown · ${parts.join(' · ')}` : '';
}

// A stored shape in a title, where no label pill stands beside it: its label, and its file name when the name is only
// the file's stem (shapes named 2.off, 3.off, … gave titles like "#4 2").
function shapeTitle(shape) {
  const { name, label, filename } = shape;
  const stem = filename ? filename.replace(/\.[^.]*$/, '') : null;
  const what = filename && (!name || name === stem) ? filename
    : name && filename ? `${name} (${filename})` : name || filename || `shape ${shape.shape_id ?? shape.id}`;
  return label ? `${label} · ${what}` : what;
}

// The record of a match, from the library listing or fetched once (a match may be outside the page loaded so far).
async function matchRecord(shapeId) {
  const known = state.shapes.get(shapeId) || state.records.get(shapeId);
  if (known) return known;
  const record = await api(`/v1/shapes/${encodeURIComponent(shapeId)}`);
  state.records.set(shapeId, record);
  return record;
}

// A match's title (label · file name), from the search result and the record when it is known.
function matchTitle(match, shapeId) {
  const known = state.shapes.get(shapeId) || state.records.get(shapeId);
  return shapeTitle({ shape_id: shapeId, ...(known || {}), ...(match || {}), filename: known && known.filename });
}

function createShapeCard(shape) {
  const card = $('#shape-card').content.firstElementChild.cloneNode(true);
  card.dataset.id = String(shape.id);
  enter(card);
  card.dataset.testid = 'shape-card';
  const del = card.querySelector('.delete');
  del.addEventListener('click', (event) => { event.stopPropagation(); confirmDelete(card, del); });
  card.querySelector('.similar').addEventListener('click', (event) => {
    event.stopPropagation();
    const s = state.shapes.get(card.dataset.id);
    if (s) searchSimilar(s);
  });
  return card;
}

function updateShapeCard(card, shape) {
  card.dataset.status = shape.status;
  card.querySelector('.name').textContent = shape.name || shape.filename || shape.id;
  card.querySelector('.name').title = shape.filename ? `${shape.name || ''} — ${shape.filename}` : shape.name || '';
  card.querySelector('.label').textContent = shape.label || '';
  const badge = card.querySelector('.status');
  badge.textContent = shape.status;
  badge.className = `badge status ${shape.status}`;
  card.querySelector('.card-stats').textContent = shape.status === 'ready'
    ? `${fmtInt(shape.n_vertices)} vertices · ${fmtInt(shape.n_descriptors)} descriptors`
    : shape.status === 'failed' ? '' : `${(shape.format || '').toUpperCase()} · waiting for a worker`;
  const error = card.querySelector('.card-error');
  error.hidden = !(shape.status === 'failed' && shape.error);
  error.textContent = shape.error || '';
  card.querySelector('.similar').hidden = shape.status !== 'ready';
  setThumb(card.querySelector('.thumb'), shape);
}

function setThumb(thumb, shape) {
  const img = thumb.querySelector('img');
  const stateNode = thumb.querySelector('.thumb-state');
  const url = shape.thumbnail_url;
  if (url && shape.status === 'ready') {
    if (img.dataset.src !== url) {
      img.dataset.src = url;
      img.onload = () => { img.hidden = false; stateNode.hidden = true; };
      img.onerror = () => { img.hidden = true; stateNode.hidden = false; stateNode.replaceChildren('no preview'); };
      img.src = url;
      img.alt = `${shape.name || 'shape'} thumbnail`;
    }
    return;
  }
  img.hidden = true;
  stateNode.hidden = false;
  const pending = awaitingThumbnail(shape);
  const text = pending ? 'rendering preview…'
    : { queued: 'queued', processing: 'describing…', ready: 'no preview', failed: 'failed', none: 'no preview' }[shape.status] || shape.status;
  const key = `${shape.status}:${pending}`;
  if (stateNode.dataset.key === key) return;
  stateNode.dataset.key = key;
  const busy = shape.status === 'queued' || shape.status === 'processing' || pending;
  stateNode.replaceChildren(...(busy ? [el('span', { class: 'spinner' })] : []), el('span', { text }));
}

function confirmDelete(card, button) {
  if (!button.classList.contains('armed')) {
    button.classList.add('armed');
    button.title = 'Click again to delete';
    button.style.background = 'var(--bad)';
    button.style.color = '#fff';
    setTimeout(() => { button.classList.remove('armed'); button.style.background = ''; button.style.color = ''; button.title = 'Delete'; }, 2500);
    return;
  }
  deleteShape(card);
}

async function deleteShape(card) {
  const id = card.dataset.id;
  card.classList.add('removing');
  try {
    await api(`/v1/shapes/${encodeURIComponent(id)}`, { method: 'DELETE' });
    state.shapes.delete(id);
    renderLibrary();
    toast('Shape deleted', 'It no longer appears in search results.', 'info', 3000);
  } catch (err) {
    card.classList.remove('removing');
    if (err.status === 404) { state.shapes.delete(id); renderLibrary(); return; }
    showError(err, 'Could not delete');
  }
}

// A thumbnail may land just after a shape turns ready; after a minute without one there will not be one.
function awaitingThumbnail(s) {
  return s.status === 'ready' && !s.thumbnail_url && Date.now() - Date.parse(s.updated_at || 0) < 60000;
}

function needsFastPoll() {
  if (state.pendingUploads > 0) return true;
  for (const s of state.shapes.values()) {
    if (s.status === 'queued' || s.status === 'processing' || awaitingThumbnail(s)) return true;
  }
  return false;
}

function schedulePoll(delay) {
  clearTimeout(state.pollTimer);
  state.pollTimer = setTimeout(async () => {
    if (!document.hidden && (state.view === 'library' || needsFastPoll())) await refreshLibrary();
    schedulePoll(needsFastPoll() ? POLL_ACTIVE_MS : POLL_IDLE_MS);
  }, delay ?? POLL_ACTIVE_MS);
}

// ---------------------------------------------------------------- uploads --------------------------------------------

async function uploadFiles(files) {
  const label = $('#upload-label').value.trim();
  const list = $('#upload-list');
  const jobs = [...files].map((file) => {
    const row = el('li', { 'data-testid': 'upload-row' }, el('span', { class: 'file', text: file.name }), el('span', { class: 'msg', text: 'waiting…' }));
    list.prepend(row);
    return { file, row };
  });
  state.pendingUploads += jobs.length;
  const worker = async () => {
    for (let job = jobs.shift(); job; job = jobs.shift()) {
      await uploadOne(job.file, label, job.row);
      state.pendingUploads -= 1;
    }
  };
  await Promise.all([worker(), worker()]); // two at a time: quick for a handful, gentle on the server for many
  schedulePoll(0);
}

async function uploadOne(file, label, row) {
  const msg = row.querySelector('.msg');
  msg.textContent = 'uploading…';
  const form = new FormData();
  form.append('file', file, file.name);
  if (label) form.append('label', label);
  try {
    const record = await postWithProgress('/v1/shapes', form, (share) => {
      msg.textContent = share < 1 ? `uploading ${Math.round(share * 100)}%` : 'checking the mesh…';
    });
    row.classList.add('done');
    msg.textContent = record.duplicate ? `already stored as “${record.name || record.id}”` : 'added to the library';
    if (record.label) { state.labels.add(record.label); renderLabelOptions(); }
    if (matchesFilter(record) && !state.shapes.has(String(record.id))) {
      state.shapes.set(String(record.id), record);
      renderLibrary();
    }
  } catch (err) {
    const { title, text } = describeError(err);
    row.classList.add('error');
    msg.textContent = text ? `${title}: ${text}` : title;
    msg.title = msg.textContent;
  }
}

function wireDropzone(zone, input, onFiles) {
  const stop = (event) => { event.preventDefault(); event.stopPropagation(); };
  ['dragenter', 'dragover'].forEach((type) => zone.addEventListener(type, (event) => { stop(event); zone.classList.add('over'); }));
  ['dragleave', 'dragend'].forEach((type) => zone.addEventListener(type, (event) => { stop(event); zone.classList.remove('over'); }));
  zone.addEventListener('drop', (event) => {
    stop(event);
    zone.classList.remove('over');
    if (event.dataTransfer && event.dataTransfer.files.length) onFiles(event.dataTransfer.files);
  });
  input.addEventListener('change', () => {
    if (input.files.length) onFiles(input.files);
    input.value = '';
  });
}

// ---------------------------------------------------------------- search ---------------------------------------------

// The number of matches asked for, within the input's bounds: the server writes its SPARSESHAPE_TOP_K_MAX into
// the input's max attribute when it serves this page.
function topK() {
  const input = $('#search-topk');
  const max = Math.max(1, Number(input.max) || 100);
  return Math.max(1, Math.min(max, Number(input.value) || 10));
}

function searchForm(extra = {}) {
  const form = new FormData();
  form.append('file', state.query.file, state.query.file.name);
  form.append('top_k', String(topK()));
  const label = $('#search-label').value;
  if (label) form.append('label', label);
  for (const [k, v] of Object.entries(extra)) form.append(k, v);
  return form;
}

function setSearchStatus(text, kind = '') {
  const node = $('#search-status');
  node.className = `search-status ${kind}`;
  node.replaceChildren(...(kind === 'busy' ? [el('span', { class: 'spinner' })] : []), el('span', { text }));
  document.body.dataset.search = kind || 'done';
}

function resetQueryViewer() {
  viewers.query.clear();
  $('#query-placeholder').hidden = false;
  $('#heat-legend').hidden = true;
  $('#query-reset').hidden = true;
  $('#query-facts').replaceChildren();
}

const QUERY_PLACEHOLDER = 'Your query appears here, coloured by how well the chosen match explains each region.';

async function searchFile(file) {
  state.query = { file, name: file.name };
  $('#query-placeholder span').textContent = QUERY_PLACEHOLDER;
  resetQueryViewer();
  location.hash = '#search';
  $('#search-drop-title').textContent = `Query: ${file.name} — drop another to replace it`;
  $('#query-title').textContent = file.name;
  await runSearch();
}

async function runSearch() {
  if (!state.query) return;
  const token = ++state.searchToken;
  state.selected = null;
  viewers.match.clear();
  $('#match-placeholder').hidden = false;
  $('#match-title').textContent = 'Click a result to compare';
  $('#match-facts').replaceChildren();
  $('#match-reset').hidden = true;
  $('#search-drop').classList.add('busy');
  setSearchStatus(state.query.file ? `Describing ${state.query.name} and ranking the library…` : `Finding shapes similar to ${state.query.name}…`, 'busy');
  try {
    const result = state.query.file
      ? await api('/v1/search', { method: 'POST', body: searchForm() })
      : await api(`/v1/shapes/${encodeURIComponent(state.query.shapeId)}/similar?top_k=${topK()}`);
    if (token !== state.searchToken) return;
    state.result = result;
    renderMatches(result);
    renderQueryFacts(result);
    const n = result.matches.length;
    setSearchStatus(n
      ? `${n} match${n === 1 ? '' : 'es'} from ${fmtInt(result.database_size)} ready shape${result.database_size === 1 ? '' : 's'} in ${fmtMs(result.timing_ms && result.timing_ms.total)}.`
      : 'No ready shapes to compare with yet: add some in the Library, or clear the label filter.');
    if (!state.query.file) showSimilarQuery(state.query.shapeId);
    if (n) await selectMatch(String(result.matches[0].shape_id));
  } catch (err) {
    if (token !== state.searchToken) return;
    const { title, text } = describeError(err);
    setSearchStatus(text ? `${title}: ${text}` : title, 'error');
    $('#matches').replaceChildren();
  } finally {
    if (token === state.searchToken) $('#search-drop').classList.remove('busy');
  }
}

function renderMatches(result) {
  const list = $('#matches');
  const max = Math.max(...result.matches.map((m) => m.distance).filter(Number.isFinite), 0);
  list.replaceChildren(...result.matches.map((m, i) => {
    const item = $('#match-item').content.firstElementChild.cloneNode(true);
    item.dataset.shapeId = String(m.shape_id);
    enter(item);
    item.dataset.rank = String(m.rank);
    item.dataset.testid = 'match';
    item.style.animationDelay = `${Math.min(i, 12) * 30}ms`;
    item.querySelector('.rank').textContent = `#${m.rank}`;
    item.querySelector('.name').textContent = m.name || m.shape_id;
    item.querySelector('.label').textContent = m.label || '';
    item.querySelector('.distance-value').textContent = fmtDistance(m.distance);
    const bar = item.querySelector('.distance-bar i');
    const share = max > 0 ? m.distance / max : 0;
    bar.style.width = `${Math.max(3, share * 100)}%`;
    item.title = `distance ${m.distance}`;
    const known = state.shapes.get(String(m.shape_id));
    const thumbnail = m.thumbnail_url !== undefined ? m.thumbnail_url : known && known.thumbnail_url;
    setThumb(item.querySelector('.thumb'), { status: thumbnail ? 'ready' : 'none', thumbnail_url: thumbnail, name: m.name });
    const open = () => selectMatch(String(m.shape_id));
    item.addEventListener('click', open);
    item.addEventListener('keydown', (event) => { if (event.key === 'Enter' || event.key === ' ') { event.preventDefault(); open(); } });
    return item;
  }));
}

function facts(node, pairs) {
  node.replaceChildren(...pairs.filter(([, v]) => v != null && v !== '').map(([k, v]) => el('div', {}, el('dt', { text: k }), el('dd', { text: String(v) }))));
}

function renderQueryFacts(result) {
  const q = result.query || {};
  const t = result.timing_ms || {};
  facts($('#query-facts'), [
    ['vertices', fmtInt(q.vertices ?? q.n_vertices)],
    ['descriptors', fmtInt(q.descriptors ?? q.n_descriptors)],
    ['boundary excluded', q.boundary_vertices_excluded != null ? fmtInt(q.boundary_vertices_excluded) : null],
    ['describe', t.describe != null ? fmtMs(t.describe) : null],
    ['score', t.score != null ? fmtMs(t.score) : null],
    ['library', result.database_size != null ? `${fmtInt(result.database_size)} shapes` : null],
  ]);
}

async function selectMatch(shapeId) {
  const token = ++state.selectToken;
  state.selected = shapeId;
  const match = state.result.matches.find((m) => String(m.shape_id) === shapeId);
  document.querySelectorAll('#matches .match').forEach((m) => m.classList.toggle('selected', m.dataset.shapeId === shapeId));
  const showTitle = () => { $('#match-title').textContent = `${match ? `#${match.rank} ` : ''}${matchTitle(match, shapeId)}`; };
  showTitle();
  if (!state.shapes.has(shapeId) && !state.records.has(shapeId)) {
    matchRecord(shapeId).then(() => { if (token === state.selectToken) showTitle(); }).catch(() => {}); // the name alone
  }
  $('#match-placeholder').hidden = true;
  $('#match-reset').hidden = false;
  facts($('#match-facts'), [
    ['distance', match ? fmtDistance(match.distance) : null],
    ['label', match && match.label],
    ['rank', match && `${match.rank} of ${state.result.matches.length}`],
  ]);
  const tasks = [loadMatchMesh(shapeId, token)];
  if (state.query.file) tasks.push(loadExplain(shapeId, token));
  await Promise.all(tasks);
}

async function loadMatchMesh(shapeId, token) {
  viewers.match.setLoading('loading mesh…');
  try {
    const mesh = await api(`/v1/shapes/${encodeURIComponent(shapeId)}/mesh`);
    if (token !== state.selectToken) return;
    viewers.match.show(mesh.vertices, mesh.faces);
    $('#match-facts').append(el('div', {}, el('dt', { text: 'vertices' }), el('dd', { text: fmtInt(mesh.vertices.length) })));
  } catch (err) {
    if (token === state.selectToken) showError(err, 'Could not load the match');
  } finally {
    if (token === state.selectToken) viewers.match.setLoading(null);
  }
}

// The query's cleaned mesh and each vertex's error under the match's dictionary. The search kept the query under
// result.query_handle, so this costs the server one scoring and no upload; when the handle is unknown (expired, or
// answered by another server process: 404), the search is re-run with explain_shape_id=<match> as before.
async function fetchExplain(shapeId) {
  const result = state.result;
  if (result && result.query_handle) {
    try {
      return await api(`/v1/search/${encodeURIComponent(result.query_handle)}/explain/${encodeURIComponent(shapeId)}`);
    } catch (err) {
      if (!(err instanceof ApiError) || err.status !== 404) throw err;
      result.query_handle = null;
    }
  }
  const again = await api(`/v1/search?explain_shape_id=${encodeURIComponent(shapeId)}`, { method: 'POST', body: searchForm() });
  if (result && state.result === result) result.query_handle = again.query_handle || null;
  return again.explain;
}

async function loadExplain(shapeId, token) {
  viewers.query.setLoading('computing heat map…');
  $('#query-placeholder').hidden = true;
  try {
    const explain = await fetchExplain(shapeId);
    if (token !== state.selectToken) return;
    if (!explain || !explain.vertices) throw new ApiError(500, 'NoExplain', 'The server did not return an explanation for this match.');
    const errors = explain.vertex_error || [];
    const heat = heatColors(errors.length === explain.vertices.length ? errors : explain.vertices.map(() => null));
    viewers.query.show(explain.vertices, explain.faces, heat.colors);
    $('#query-reset').hidden = false;
    $('#heat-legend').hidden = false;
    $('#legend-min').textContent = fmtDistance(heat.lo);
    $('#legend-max').textContent = `${heat.clipped ? '≥ ' : ''}${fmtDistance(heat.hi)}`;
    $('.legend-excluded').hidden = heat.excluded === 0;
    $('.legend-excluded').lastChild.textContent = `excluded: ${fmtInt(heat.excluded)} boundary vert${heat.excluded === 1 ? 'ex' : 'ices'}`;
    const match = state.result.matches.find((m) => String(m.shape_id) === shapeId);
    $('#query-title').textContent = `${state.query.name}  —  explained by ${matchTitle(match, shapeId)}`;
  } catch (err) {
    if (token !== state.selectToken) return;
    showError(err, 'Could not compute the heat map');
    if (!viewers.query.mesh) {
      const { title, text } = describeError(err);
      $('#query-placeholder span').textContent = `The query could not be shown. ${title}${text ? `: ${text}` : ''}`;
      $('#query-placeholder').hidden = false;
    }
  } finally {
    if (token === state.selectToken) viewers.query.setLoading(null);
  }
}

// "Find similar" from a library card: the stored shape is the query; no file, so no heat map.
function searchSimilar(shape) {
  state.query = { shapeId: shape.id, name: shapeTitle(shape) };
  location.hash = '#search';
  $('#search-drop-title').textContent = `Similar to “${state.query.name}” — or drop a query mesh`;
  $('#query-title').textContent = state.query.name;
  resetQueryViewer();
  runSearch();
}

async function showSimilarQuery(shapeId) {
  viewers.query.setLoading('loading mesh…');
  $('#query-placeholder').hidden = true;
  try {
    const mesh = await api(`/v1/shapes/${encodeURIComponent(shapeId)}/mesh`);
    viewers.query.show(mesh.vertices, mesh.faces);
    $('#query-reset').hidden = false;
  } catch (err) {
    showError(err, 'Could not load the query shape');
  } finally {
    viewers.query.setLoading(null);
  }
}

// ---------------------------------------------------------------- start ----------------------------------------------

function wireApiKey() {
  const button = $('#key-btn');
  const pop = $('#key-pop');
  const input = $('#api-key');
  const show = (open) => { pop.hidden = !open; button.setAttribute('aria-expanded', String(open)); if (open) input.focus(); };
  const mark = () => { button.classList.toggle('set', Boolean(apiKey)); button.title = apiKey ? 'API key set' : 'API key'; };
  const store = (value) => {
    apiKey = value;
    try { if (value) localStorage.setItem(KEY_STORAGE, value); else localStorage.removeItem(KEY_STORAGE); } catch (err) { /* private mode */ }
    mark();
  };
  button.addEventListener('click', () => { input.value = apiKey; show(pop.hidden); });
  pop.addEventListener('submit', (event) => { event.preventDefault(); store(input.value.trim()); show(false); toast(apiKey ? 'API key saved' : 'API key cleared', '', 'info', 2500); });
  $('#key-clear').addEventListener('click', () => { input.value = ''; store(''); show(false); });
  document.addEventListener('keydown', (event) => { if (event.key === 'Escape') show(false); });
  mark();
}

function start() {
  wireApiKey();
  const topKInput = $('#search-topk');
  if (Number(topKInput.value) > Number(topKInput.max)) topKInput.value = topKInput.max;
  viewers.query = new Viewer($('#query-viewer'));
  viewers.match = new Viewer($('#match-viewer'));
  viewers.query.peers = [viewers.match];
  viewers.match.peers = [viewers.query];
  $('#query-reset').onclick = () => viewers.query.resetView();
  $('#match-reset').onclick = () => viewers.match.resetView();

  wireDropzone($('#upload-drop'), $('#upload-input'), uploadFiles);
  wireDropzone($('#search-drop'), $('#search-input'), (files) => searchFile(files[0]));
  // Dropping a file anywhere on the page must not navigate away from it.
  ['dragover', 'drop'].forEach((type) => window.addEventListener(type, (event) => event.preventDefault()));

  $('#filter-label').addEventListener('change', (event) => { state.filter.label = event.target.value; state.loadedMore = false; state.shapes.clear(); refreshLibrary(); });
  $('#filter-status').addEventListener('click', (event) => {
    const chip = event.target.closest('.chip');
    if (!chip) return;
    document.querySelectorAll('#filter-status .chip').forEach((c) => {
      c.classList.toggle('active', c === chip);
      c.setAttribute('aria-checked', String(c === chip));
    });
    state.filter.status = chip.dataset.status;
    state.loadedMore = false;
    state.shapes.clear();
    refreshLibrary();
  });
  $('#library-more').addEventListener('click', () => refreshLibrary({ append: true }));
  $('#search-label').addEventListener('change', () => { if (state.query) runSearch(); });
  $('#search-topk').addEventListener('change', () => { if (state.query) runSearch(); });
  document.addEventListener('visibilitychange', () => { if (!document.hidden) schedulePoll(0); });
  window.addEventListener('hashchange', route);

  route();
  checkHealth();
  setInterval(checkHealth, 15000);
  loadLabels();
  refreshLibrary().then(() => schedulePoll());
  document.body.dataset.ready = '1';
}

start();
