// DreamFly operator console, browser side. This file owns everything the browser does: the
// login gate, the hash router (#/ = fleet, #/uav/<name> = one UAV), the WebSocket feed with
// reconnects, the per-UAV state kept in memory, the rendering of both pages, and sending
// operator commands. The server contract it follows is docs/console.md.
'use strict';

const HISTORY_MAX = 300;       // decision events kept for the open UAV
const PATH_MAX = 5000;         // map points kept for the open UAV
const PAGE_SIZE = 20;          // fleet rows per page
const INSTRUCTION_CHARS = 70;  // fleet table truncation
const BACKOFF_MIN_MS = 500;
const BACKOFF_MAX_MS = 10000;

const ACTION_LABELS = {
  forward_3m: ['↑', 'forward 3 m'],
  forward_6m: ['⇑', 'forward 6 m'],
  forward_9m: ['⤊', 'forward 9 m'],
  turn_left: ['↶', 'turn left'],
  turn_right: ['↷', 'turn right'],
  up: ['⤒', 'up'],
  down: ['⤓', 'down'],
  left: ['←', 'left'],
  right: ['→', 'right'],
  stop: ['■', 'stop'],
};

const LATENCY_PARTS = [
  ['queue', 'queue_ms'],
  ['router', 'router_ms'],
  ['memory', 'memory_ms'],
  ['sampler', 'sampler_ms'],
  ['litestop', 'litestop_ms'],
];

const state = {
  operator: null,
  summaries: new Map(),  // uav name → latest UavSummary
  route: { page: 'fleet' },
  fleetPage: 0,
  filter: '',
  detail: null,          // the open UAV: { uav, events, path, goal, cameraSeq }
  pending: null,         // the last command sent: { uav, id }
  dropped: 0,
  ws: null,
  backoffMs: BACKOFF_MIN_MS,
  reconnectTimer: null,
};

const $ = (id) => document.getElementById(id);

// ---------------------------------------------------------------------------------------
// Formatting and DOM helpers. Data only ever reaches the DOM through textContent or
// setAttribute, so nothing from the fleet is parsed as markup.

function fmt(value, digits = 1) {
  return typeof value === 'number' && Number.isFinite(value) ? value.toFixed(digits) : '—';
}

function text(value) {
  return value === null || value === undefined || value === '' ? '—' : String(value);
}

function truncate(s, n) {
  if (!s) return '—';
  return s.length > n ? s.slice(0, n - 1) + '…' : s;
}

function el(tag, className, content) {
  const node = document.createElement(tag);
  if (className) node.className = className;
  if (content !== undefined) node.textContent = content;
  return node;
}

const SVG_NS = 'http://www.w3.org/2000/svg';

function svgEl(tag, attrs = {}, content) {
  const node = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
  if (content !== undefined) node.textContent = content;
  return node;
}

function setText(node, value) {
  // Skipping unchanged text keeps the browser from re-laying out rows that did not change.
  if (node.textContent !== value) node.textContent = value;
}

function statusBadge(node, status) {
  setText(node, text(status));
  node.className = `badge status-${status || 'UNKNOWN'}`;
}

function uavPath(uav, rest = '') {
  return `/api/uav/${encodeURIComponent(uav)}${rest}`;
}

// ---------------------------------------------------------------------------------------
// HTTP

class Unauthorized extends Error {}

async function request(path, { method = 'GET', body } = {}) {
  const init = { method, headers: {} };
  if (body !== undefined) {
    init.headers['Content-Type'] = 'application/json';
    init.body = JSON.stringify(body);
  }
  const res = await fetch(path, init);
  let data = null;
  try {
    data = await res.json();
  } catch {
    // 204 and some errors carry no JSON; the status alone says enough.
  }
  return { status: res.status, ok: res.ok, data };
}

// For every call that needs an operator: a 401 means the session is gone, so go to login.
async function authed(path, opts) {
  const res = await request(path, opts);
  if (res.status === 401) {
    showLogin('Session expired, log in again.');
    throw new Unauthorized(path);
  }
  return res;
}

function errorText(res) {
  return (res.data && res.data.error) || `HTTP ${res.status}`;
}

// ---------------------------------------------------------------------------------------
// Login and session

async function boot() {
  bindUi();
  try {
    const res = await request('/api/me');
    if (res.ok) enterApp(res.data.operator);
    else showLogin('');
  } catch {
    showLogin('Console unreachable.');
  }
}

function showLogin(message) {
  closeSocket();
  state.operator = null;
  state.summaries.clear();
  state.detail = null;
  state.pending = null;
  $('app-view').hidden = true;
  $('login-view').hidden = false;
  $('login-error').textContent = message;
  $('login-token').focus();
}

async function login(event) {
  event.preventDefault();
  const token = $('login-token').value;
  $('login-error').textContent = '';
  try {
    const res = await request('/api/login', { method: 'POST', body: { token } });
    if (res.ok) {
      $('login-token').value = '';
      enterApp(res.data.operator);
    } else if (res.status === 401) {
      $('login-error').textContent = (res.data && res.data.error) || 'Wrong token.';
    } else {
      $('login-error').textContent = `Login failed: ${errorText(res)}`;
    }
  } catch {
    $('login-error').textContent = 'Console unreachable.';
  }
}

async function logout() {
  try {
    await request('/api/logout', { method: 'POST' });
  } catch {
    // Unreachable server: the cookie may outlive this page, but the operator asked to leave.
  }
  showLogin('');
}

function enterApp(operator) {
  state.operator = operator;
  $('operator-name').textContent = operator;
  $('login-view').hidden = true;
  $('app-view').hidden = false;
  state.backoffMs = BACKOFF_MIN_MS;
  connectSocket();
  loadFleet();
  route();
}

// ---------------------------------------------------------------------------------------
// Data loading

async function loadFleet() {
  try {
    const res = await authed('/api/fleet');
    if (!res.ok) return;
    $('fleet-name').textContent = `fleet ${res.data.fleet}`;
    for (const s of res.data.uavs) applySummary(s);
  } catch (err) {
    if (!(err instanceof Unauthorized)) console.warn('fleet load failed', err);
  }
}

function openDetail(uav) {
  state.detail = { uav, events: [], path: [], goal: null, cameraSeq: 0 };
  $('command-feedback').textContent = '';
  $('uav-error').textContent = '';
  $('camera').removeAttribute('src');
  loadDetail();
}

// Fetches the open UAV's history. Events that arrived over the WebSocket while the request
// was in flight are newer than the answer, so they are kept after it rather than lost.
async function loadDetail() {
  const detail = state.detail;
  if (!detail) return;
  let res;
  try {
    res = await authed(uavPath(detail.uav));
  } catch (err) {
    if (!(err instanceof Unauthorized) && state.detail === detail) {
      $('uav-error').textContent = 'Could not load this UAV.';
    }
    return;
  }
  if (state.detail !== detail) return;  // the operator moved on meanwhile
  if (!res.ok) {
    $('uav-error').textContent = res.status === 404 ? `No UAV named “${detail.uav}”.` : errorText(res);
    return;
  }
  $('uav-error').textContent = '';
  const { summary, events, path, goal } = res.data;
  const lastTime = events.length ? events[events.length - 1].time_us : -Infinity;
  detail.events = events.concat(detail.events.filter((e) => e.time_us > lastTime)).slice(-HISTORY_MAX);
  detail.path = path.map(([x, y]) => [x, y]).slice(-PATH_MAX);
  detail.goal = goal;
  detail.cameraSeq = Math.max(detail.cameraSeq, summary.camera_seq || 0);
  applySummary(summary);
  markDirty('summary', 'events', 'camera');
}

// ---------------------------------------------------------------------------------------
// WebSocket feed

function connectSocket() {
  closeSocket();  // never two feeds at once, whoever asked for this one
  const scheme = location.protocol === 'https:' ? 'wss:' : 'ws:';
  const ws = new WebSocket(`${scheme}//${location.host}/ws`);
  state.ws = ws;
  ws.onopen = () => {
    state.backoffMs = BACKOFF_MIN_MS;
    setWsState(true);
    sendWatch();
  };
  ws.onmessage = (msg) => {
    try {
      handleFrame(JSON.parse(msg.data));
    } catch (err) {
      console.warn('bad frame', err);
    }
  };
  ws.onclose = () => {
    if (state.ws !== ws) return;  // closed on purpose (logout)
    setWsState(false);
    scheduleReconnect();
  };
}

// The server sends a UAV's decisions and camera notices only to browsers showing its page.
function sendWatch() {
  const ws = state.ws;
  if (!ws || ws.readyState !== WebSocket.OPEN) return;  // onopen sends it
  const uav = state.route.page === 'uav' ? state.route.uav : null;
  ws.send(JSON.stringify({ watch: uav }));
}

function scheduleReconnect() {
  const delay = state.backoffMs;
  state.backoffMs = Math.min(state.backoffMs * 2, BACKOFF_MAX_MS);
  state.reconnectTimer = setTimeout(reconnect, delay);
}

// A refused upgrade looks like any other close, so ask whether the session is still valid
// before trying again. Frames were missed while down: resync everything shown.
async function reconnect() {
  try {
    const res = await authed('/api/me');
    if (!res.ok) throw new Error(errorText(res));
  } catch (err) {
    if (!(err instanceof Unauthorized)) scheduleReconnect();
    return;
  }
  if (!state.operator) return;  // logged out while asking
  connectSocket();
  loadFleet();
  if (state.detail) loadDetail();
}

function closeSocket() {
  clearTimeout(state.reconnectTimer);
  const ws = state.ws;
  state.ws = null;
  if (ws) ws.close();
  setWsState(false);
}

function setWsState(live) {
  const node = $('ws-state');
  node.textContent = live ? 'live' : 'reconnecting';
  node.classList.toggle('live', live);
}

function handleFrame(frame) {
  switch (frame.type) {
    case 'hello':
      $('fleet-name').textContent = `fleet ${frame.fleet}`;
      break;
    case 'uav':
      applySummary(frame.summary);
      break;
    case 'event':
      applyEvent(frame.uav, frame.event);
      break;
    case 'camera':
      applyCamera(frame.uav, frame.seq);
      break;
    case 'lagged':
      applyLagged(frame.dropped);
      break;
  }
}

function applySummary(summary) {
  // A fetched summary can be older than one the WebSocket delivered while it was in flight.
  const known = state.summaries.get(summary.uav);
  if (known && known.last_seen_ms > summary.last_seen_ms) return;
  state.summaries.set(summary.uav, summary);
  markDirty('fleet');
  const detail = state.detail;
  if (!detail || detail.uav !== summary.uav) return;
  if (summary.pose) extendPath(detail, summary.pose);
  checkAck(summary);
  markDirty('summary');
}

function applyEvent(uav, event) {
  const detail = state.detail;
  if (!detail || detail.uav !== uav) return;
  // The server re-sends a decision once the edge reports its round trip (network_ms):
  // same episode and step means the same decision, updated in place.
  const last = detail.events[detail.events.length - 1];
  if (last && last.episode === event.episode && last.step === event.step) {
    detail.events[detail.events.length - 1] = event;
    markDirty('events');
    return;
  }
  detail.events.push(event);
  detail.liveEvent = event;
  if (detail.events.length > HISTORY_MAX) detail.events.splice(0, detail.events.length - HISTORY_MAX);
  extendPath(detail, event.pose);
  markDirty('events');
}

function applyCamera(uav, seq) {
  const detail = state.detail;
  if (!detail || detail.uav !== uav || seq <= detail.cameraSeq) return;
  detail.cameraSeq = seq;
  markDirty('camera');
}

function applyLagged(dropped) {
  state.dropped += dropped;
  const node = $('lagged');
  node.hidden = false;
  node.textContent = `dropped ${state.dropped}`;
  // Missed frames may include summaries and events: fetch the truth again.
  loadFleet();
  if (state.detail) loadDetail();
}

function extendPath(detail, pose) {
  const last = detail.path[detail.path.length - 1];
  // Telemetry repeats the pose while hovering; only movement adds a point.
  if (last && Math.hypot(pose.x - last[0], pose.y - last[1]) < 0.05) return;
  detail.path.push([pose.x, pose.y]);
  if (detail.path.length > PATH_MAX) detail.path.shift();
}

// ---------------------------------------------------------------------------------------
// Router

function route() {
  if (!state.operator) return;  // enterApp routes once logged in
  const match = /^#\/uav\/(.+)$/.exec(location.hash);
  if (match) {
    const uav = decodeURIComponent(match[1]);
    state.route = { page: 'uav', uav };
    // Watch first, then fetch the history: a decision in between is then sent, not lost.
    sendWatch();
    if (!state.detail || state.detail.uav !== uav) openDetail(uav);
  } else {
    state.route = { page: 'fleet' };
    state.detail = null;
    sendWatch();
  }
  $('fleet-page').hidden = state.route.page !== 'fleet';
  $('uav-page').hidden = state.route.page !== 'uav';
  markDirty('fleet', 'summary', 'events', 'camera');
}

// ---------------------------------------------------------------------------------------
// Render scheduling: updates only mark parts dirty; one animation frame redraws them, so a
// burst of frames from 64 UAVs costs one redraw per part per frame.

const dirty = new Set();
let frameRequested = false;

function markDirty(...parts) {
  for (const p of parts) dirty.add(p);
  if (!frameRequested) {
    frameRequested = true;
    requestAnimationFrame(renderFrame);
  }
}

function renderFrame() {
  frameRequested = false;
  const parts = new Set(dirty);
  dirty.clear();
  if (state.route.page === 'fleet') {
    if (parts.has('fleet')) renderFleet();
    return;
  }
  if (!state.detail) return;
  if (parts.has('summary')) renderUavHead();
  if (parts.has('camera')) renderCamera();
  if (parts.has('events')) renderEventParts();
  if (parts.has('summary') || parts.has('events')) renderMap();
}

// ---------------------------------------------------------------------------------------
// Fleet page

const fleetRows = new Map();  // uav name → { tr, cells }: rows are reused so clicks survive redraws

function filteredUavs() {
  const needle = state.filter.trim().toLowerCase();
  const all = [...state.summaries.values()].sort((a, b) => a.uav.localeCompare(b.uav));
  if (!needle) return all;
  return all.filter((s) =>
    [s.uav, s.status, s.reason, s.instruction].some((v) => v && v.toLowerCase().includes(needle)));
}

function renderFleet() {
  const list = filteredUavs();
  const pages = Math.max(1, Math.ceil(list.length / PAGE_SIZE));
  state.fleetPage = Math.max(0, Math.min(state.fleetPage, pages - 1));
  const start = state.fleetPage * PAGE_SIZE;
  const visible = list.slice(start, start + PAGE_SIZE);

  const rows = visible.map((s) => {
    const row = fleetRow(s.uav);
    fillFleetRow(row.cells, s);
    return row.tr;
  });
  const tbody = $('fleet-table').tBodies[0];
  const same = rows.length === tbody.children.length && rows.every((tr, i) => tbody.children[i] === tr);
  if (!same) tbody.replaceChildren(...rows);

  $('fleet-empty').hidden = list.length > 0;
  setText($('fleet-page-info'), list.length
    ? `${start + 1}–${start + visible.length} of ${list.length}` : '0 of 0');
  $('fleet-prev').disabled = state.fleetPage === 0;
  $('fleet-next').disabled = state.fleetPage >= pages - 1;
}

function fleetRow(uav) {
  let row = fleetRows.get(uav);
  if (row) return row;
  const tr = el('tr');
  tr.dataset.uav = uav;
  const badge = el('span', 'badge');
  const reason = el('span', 'reason');
  const statusCell = el('td');
  statusCell.append(badge, reason);
  const cells = {
    name: el('td', 'name', uav), badge, reason,
    instruction: el('td', 'instruction-cell'),
    step: el('td', 'num'), latency: el('td', 'num'), pstop: el('td', 'num'),
  };
  tr.append(cells.name, statusCell, cells.instruction, cells.step, cells.latency, cells.pstop);
  row = { tr, cells };
  fleetRows.set(uav, row);
  return row;
}

function fillFleetRow(cells, s) {
  statusBadge(cells.badge, s.status);
  setText(cells.reason, s.reason || '');
  setText(cells.instruction, truncate(s.instruction, INSTRUCTION_CHARS));
  cells.instruction.title = s.instruction || '';
  setText(cells.step, text(s.step));
  setText(cells.latency, fmt(s.last_latency_ms));
  setText(cells.pstop, fmt(s.p_stop, 3));
}

function onFleetClick(event) {
  const tr = event.target.closest('tr[data-uav]');
  if (tr) location.hash = `#/uav/${encodeURIComponent(tr.dataset.uav)}`;
}

// ---------------------------------------------------------------------------------------
// UAV page

function currentSummary() {
  return state.summaries.get(state.detail.uav);
}

function latestEvent() {
  const events = state.detail.events;
  return events.length ? events[events.length - 1] : null;
}

function renderUavHead() {
  const s = currentSummary();
  setText($('uav-name'), state.detail.uav);
  statusBadge($('uav-status'), s?.status);
  setText($('uav-reason'), s?.reason || '');
  setText($('uav-instruction'), text(s?.instruction));
  setText($('uav-episode'), text(s?.episode));
  setText($('uav-step'), text(s?.step));
  if (!latestEvent()) setText($('pstop-value'), fmt(s?.p_stop, 3));
  renderNotices(s?.notices || []);
}

// The autopilot's latest lines, newest first, as text (never markup).
function renderNotices(notices) {
  const list = $('notices');
  $('notices-none').hidden = notices.length > 0;
  const rows = notices.slice().reverse().map((n) => {
    const item = el('li', 'notice');
    item.append(el('span', 'muted', new Date(n.time_ms).toLocaleTimeString()), ' ', n.text);
    return item;
  });
  list.replaceChildren(...rows);
}

function renderCamera() {
  const seq = state.detail.cameraSeq;
  const img = $('camera');
  $('camera-none').hidden = seq > 0;
  img.hidden = seq === 0;
  if (seq > 0) {
    const src = `${uavPath(state.detail.uav, '/camera.jpg')}?seq=${seq}`;
    if (img.getAttribute('src') !== src) img.setAttribute('src', src);
  }
}

function renderEventParts() {
  const event = latestEvent();
  renderChunk(event);
  renderMemory(event);
  renderPstop();
  renderLatency(event);
  measureEventToDom();
}

// The console's update-latency benchmark (console/tests/browser/latency.bench.mjs) reads
// these: for each decision that arrived live, cloud reply time -> its chunk in the DOM, in ms.
// Cloud, console and browser share one clock only on one machine; elsewhere this is skewed.
window.dreamflyMetrics = { eventToDomMs: [] };

function measureEventToDom() {
  const detail = state.detail;
  const live = detail && detail.liveEvent;
  if (!live) return;
  detail.liveEvent = null;
  const samples = window.dreamflyMetrics.eventToDomMs;
  samples.push(Date.now() - live.time_us / 1000);
  if (samples.length > 100000) samples.shift();
}

// --- chunk

function renderChunk(event) {
  const box = $('chunk');
  const note = $('chunk-note');
  if (!event) {
    box.replaceChildren();
    note.textContent = 'No decision yet.';
    return;
  }
  box.replaceChildren(...event.chunk.map((name, i) => actionCard(name, i)));
  note.textContent = event.termination && event.termination !== 'none'
    ? `Terminated (${event.termination}): the UAV executes “${event.action}” instead of the chunk.`
    : `Step ${event.step}: executing the first action, replanning at the next observation.`;
}

function actionCard(name, i) {
  const [arrow, label] = ACTION_LABELS[name] || ['?', name];
  const card = el('div', `action ${i === 0 ? 'executed' : 'planned'}`);
  card.title = name;
  card.append(
    el('span', 'action-arrow', arrow),
    el('span', 'action-label', label),
    el('span', 'action-tag', i === 0 ? 'executed' : `planned +${i}`));
  return card;
}

// --- memory

function renderMemory(event) {
  const box = $('memory');
  const slots = event ? event.memory : [];
  // Slots are reused by position: replacing the <img> on each step would flash blank tiles.
  while (box.children.length > slots.length) box.lastChild.remove();
  while (box.children.length < slots.length) box.append(slotTile());
  slots.forEach((slot, i) => fillSlot(box.children[i], slot, event.step));
}

function slotTile() {
  const tile = el('div', 'slot');
  // Empty alt: a crop that failed to load then shows nothing instead of a broken-image icon.
  const img = el('img');
  img.alt = '';
  tile.append(
    el('span', 'slot-index'), el('span', 'slot-badge'), img,
    el('span', 'slot-age'), el('span', 'slot-source'), el('span', 'slot-utility'));
  return tile;
}

function fillSlot(tile, slot, step) {
  const q = (cls) => tile.querySelector(`.${cls}`);
  tile.className = `slot ${slot.valid ? 'valid' : 'invalid'}`;
  setText(q('slot-index'), `#${slot.index}`);
  const img = tile.querySelector('img');
  if (!slot.valid) {
    setText(q('slot-badge'), '');
    q('slot-badge').title = '';
    img.hidden = true;
    setText(q('slot-age'), 'empty');
    setText(q('slot-source'), '');
    setText(q('slot-utility'), '');
    return;
  }
  setText(q('slot-badge'), slot.has_prototype ? 'A+P' : 'A');
  q('slot-badge').title = slot.has_prototype ? 'anchor + prototype' : 'anchor only';
  img.hidden = !slot.has_crop;
  if (slot.has_crop) {
    const src = `${uavPath(state.detail.uav, `/slot/${slot.index}.png`)}?step=${step}`;
    if (img.getAttribute('src') !== src) img.setAttribute('src', src);
  }
  setText(q('slot-age'), `δ ${slot.age}`);
  setText(q('slot-source'), `from step ${slot.source_step}`);
  setText(q('slot-utility'), `utility ${fmt(slot.utility, 2)}`);
}

// --- stop probability timeline

const PSTOP_W = 900, PSTOP_H = 180;
const PSTOP_PAD = { left: 34, right: 10, top: 10, bottom: 22 };

function renderPstop() {
  const svg = $('pstop');
  const all = state.detail.events;
  const last = all[all.length - 1];
  setText($('pstop-value'), fmt(last ? last.p_stop : currentSummary()?.p_stop, 3));
  // Steps restart with each episode, so the timeline shows the current one only.
  const events = last ? all.filter((e) => e.episode === last.episode) : [];
  const minStep = events.length ? events[0].step : 0;
  const maxStep = Math.max(minStep + 1, events.length ? events[events.length - 1].step : 1);
  const plotW = PSTOP_W - PSTOP_PAD.left - PSTOP_PAD.right;
  const plotH = PSTOP_H - PSTOP_PAD.top - PSTOP_PAD.bottom;
  const x = (step) => PSTOP_PAD.left + ((step - minStep) / (maxStep - minStep)) * plotW;
  const y = (p) => PSTOP_PAD.top + (1 - p) * plotH;

  const nodes = [
    svgEl('rect', { x: PSTOP_PAD.left, y: PSTOP_PAD.top, width: plotW, height: plotH, class: 'plot-bg' }),
    svgEl('text', { x: PSTOP_PAD.left - 6, y: y(1) + 4, class: 'axis-label', 'text-anchor': 'end' }, '1'),
    svgEl('text', { x: PSTOP_PAD.left - 6, y: y(0) + 4, class: 'axis-label', 'text-anchor': 'end' }, '0'),
    svgEl('text', { x: x(minStep), y: PSTOP_H - 6, class: 'axis-label' }, `step ${minStep}`),
    svgEl('text', { x: x(maxStep), y: PSTOP_H - 6, class: 'axis-label', 'text-anchor': 'end' }, `${maxStep}`),
  ];
  if (last) {
    const eta = last.threshold;
    nodes.push(
      svgEl('line', { x1: x(minStep), x2: x(maxStep), y1: y(eta), y2: y(eta), class: 'threshold' }),
      svgEl('text', { x: x(maxStep) - 4, y: y(eta) - 4, class: 'axis-label', 'text-anchor': 'end' },
        `η = ${fmt(eta, 2)}`),
      svgEl('polyline', {
        class: 'pstop-line',
        points: events.map((e) => `${x(e.step).toFixed(1)},${y(e.p_stop).toFixed(1)}`).join(' '),
      }));
    for (const e of events) {
      if (e.termination === 'lite_stop' || e.termination === 'action_stop') {
        nodes.push(terminationMarker(e.termination, x(e.step), y(e.p_stop), e.step));
      }
    }
  }
  svg.replaceChildren(...nodes);
}

function terminationMarker(kind, cx, cy, step) {
  const marker = kind === 'lite_stop'
    ? svgEl('circle', { cx, cy, r: 5, class: 'marker marker-lite_stop' })
    : svgEl('rect', { x: cx - 4.5, y: cy - 4.5, width: 9, height: 9, class: 'marker marker-action_stop' });
  marker.append(svgEl('title', {}, `${kind} at step ${step}`));
  return marker;
}

// --- map

const MAP_W = 400, MAP_H = 300, MAP_MARGIN = 24, MAP_MIN_SPAN_M = 20;

function renderMap() {
  const svg = $('map');
  const detail = state.detail;
  const s = currentSummary();
  const pose = s?.pose || latestEvent()?.pose || null;
  const goal = s?.goal || detail.goal;
  const points = detail.path.slice();
  if (goal) points.push([goal[0], goal[1]]);
  if (pose) points.push([pose.x, pose.y]);
  if (!points.length) {
    svg.replaceChildren(svgEl('text', { x: MAP_W / 2, y: MAP_H / 2, class: 'axis-label', 'text-anchor': 'middle' },
      'no position yet'));
    return;
  }
  const { project, metresPerPx } = mapProjection(points);
  const nodes = [svgEl('rect', { x: 0, y: 0, width: MAP_W, height: MAP_H, class: 'plot-bg' })];
  if (detail.path.length > 1) {
    nodes.push(svgEl('polyline', {
      class: 'flown-path',
      points: detail.path.map((p) => project(p).map((v) => v.toFixed(1)).join(',')).join(' '),
    }));
  }
  if (goal) nodes.push(goalMarker(project([goal[0], goal[1]])));
  if (pose) nodes.push(poseMarker(project([pose.x, pose.y]), pose.yaw));
  nodes.push(...scaleBar(metresPerPx));
  svg.replaceChildren(...nodes);
}

// Fits all points with a margin at one scale for both axes; world y (north) grows up, SVG y down.
function mapProjection(points) {
  const xs = points.map((p) => p[0]);
  const ys = points.map((p) => p[1]);
  const minX = Math.min(...xs), maxX = Math.max(...xs);
  const minY = Math.min(...ys), maxY = Math.max(...ys);
  const spanX = Math.max(maxX - minX, MAP_MIN_SPAN_M);
  const spanY = Math.max(maxY - minY, MAP_MIN_SPAN_M);
  const pxPerM = Math.min((MAP_W - 2 * MAP_MARGIN) / spanX, (MAP_H - 2 * MAP_MARGIN) / spanY);
  const cx = (minX + maxX) / 2, cy = (minY + maxY) / 2;
  const project = ([x, y]) => [MAP_W / 2 + (x - cx) * pxPerM, MAP_H / 2 - (y - cy) * pxPerM];
  return { project, metresPerPx: 1 / pxPerM };
}

function goalMarker([gx, gy]) {
  const g = svgEl('g', { class: 'goal', transform: `translate(${gx.toFixed(1)},${gy.toFixed(1)})` });
  g.append(
    svgEl('circle', { r: 7 }), svgEl('circle', { r: 2.5 }),
    svgEl('title', {}, 'goal'));
  return g;
}

function poseMarker([px, py], yaw) {
  // Yaw is counter-clockwise from east; with y flipped, SVG's clockwise rotate needs -yaw.
  const deg = (-(yaw || 0) * 180) / Math.PI;
  const g = svgEl('g', { class: 'pose', transform: `translate(${px.toFixed(1)},${py.toFixed(1)}) rotate(${deg.toFixed(1)})` });
  g.append(svgEl('polygon', { points: '11,0 -7,6 -7,-6' }), svgEl('title', {}, 'current pose'));
  return g;
}

function scaleBar(metresPerPx) {
  const target = 80 * metresPerPx;  // about 80 px long
  const pow = 10 ** Math.floor(Math.log10(target));
  const metres = [1, 2, 5, 10].map((m) => m * pow).filter((m) => m <= target).pop();
  const len = metres / metresPerPx;
  const x0 = 12, y0 = MAP_H - 12;
  return [
    svgEl('path', { d: `M${x0},${y0 - 5} V${y0} H${(x0 + len).toFixed(1)} V${y0 - 5}`, class: 'scale-bar' }),
    svgEl('text', { x: x0 + len / 2, y: y0 - 6, class: 'axis-label', 'text-anchor': 'middle' },
      `${metres >= 1 ? metres : metres.toPrecision(1)} m`),
  ];
}

// --- latency

function renderLatency(event) {
  const box = $('latency');
  if (!event) {
    box.replaceChildren(el('p', 'muted', 'No decision yet.'));
    return;
  }
  const t = event.timing;
  const parts = LATENCY_PARTS.map(([label, key]) => [label, t[key]]);
  parts.push(['network', event.network_ms]);
  const max = Math.max(1e-3, ...parts.map(([, v]) => (typeof v === 'number' ? v : 0)));
  const rows = parts.map(([label, v]) => latencyRow(label, v, max));
  rows.push(el('p', 'latency-total muted',
    `cloud total ${fmt(t.total_ms)} ms · batch size ${text(t.batch_size)}`));
  box.replaceChildren(...rows);
}

function latencyRow(label, value, max) {
  const row = el('div', 'latency-row');
  const track = el('div', 'bar-track');
  const bar = el('div', `bar bar-${label}`);
  bar.style.width = `${typeof value === 'number' ? Math.max(0, (value / max) * 100) : 0}%`;
  track.append(bar);
  row.append(el('span', 'latency-label', label), track,
    el('span', 'latency-value', value === null || value === undefined ? '—' : `${fmt(value)} ms`));
  return row;
}

// ---------------------------------------------------------------------------------------
// Commands

const COMMAND_TEXT = {
  hover: 'Hover: hold the current position?',
  resume: 'Resume the mission?',
  land: 'Land now?',
};

function confirmDialog(message) {
  const dialog = $('confirm-dialog');
  $('confirm-message').textContent = message;
  dialog.hidden = false;
  $('confirm-no').focus();
  return new Promise((resolve) => {
    const finish = (answer) => {
      dialog.hidden = true;
      $('confirm-yes').onclick = $('confirm-no').onclick = dialog.onkeydown = null;
      resolve(answer);
    };
    $('confirm-yes').onclick = () => finish(true);
    $('confirm-no').onclick = () => finish(false);
    dialog.onkeydown = (e) => { if (e.key === 'Escape') finish(false); };
  });
}

async function commandClicked(kind) {
  const uav = state.detail?.uav;
  if (!uav) return;
  const body = { kind };
  let question = `${uav}: ${COMMAND_TEXT[kind]}`;
  if (kind === 'start_mission') {
    body.instruction = $('mission-instruction').value.trim();
    if (!body.instruction) {
      showFeedback('Enter an instruction first.', 'error');
      return;
    }
    question = `${uav}: start a mission with “${truncate(body.instruction, 120)}”?`;
  }
  if (await confirmDialog(question)) sendCommand(uav, body);
}

async function sendCommand(uav, body) {
  showFeedback('sending…', '');
  let res;
  try {
    res = await authed(uavPath(uav, '/command'), { method: 'POST', body });
  } catch (err) {
    if (!(err instanceof Unauthorized)) showFeedback('error: console unreachable', 'error');
    return;
  }
  if (state.detail?.uav !== uav) return;
  if (res.status !== 202) {
    const why = res.status === 413 ? 'instruction too long' : errorText(res);
    showFeedback(`error: ${why}`, 'error');
    return;
  }
  state.pending = { uav, id: res.data.id };
  showFeedback('sent, waiting for the edge…', 'pending');
  // The ack may have overtaken the HTTP answer on the WebSocket.
  const summary = state.summaries.get(uav);
  if (summary) checkAck(summary);
}

function checkAck(summary) {
  const pending = state.pending;
  const ack = summary.ack;
  if (!pending || pending.uav !== summary.uav || !ack || ack.command_id !== pending.id) return;
  state.pending = null;
  showFeedback(`${ack.accepted ? 'acknowledged' : 'refused'}: ${ack.message}`, ack.accepted ? 'ok' : 'error');
}

function showFeedback(message, kind) {
  const node = $('command-feedback');
  node.textContent = message;
  node.className = `feedback ${kind}`;
}

// ---------------------------------------------------------------------------------------
// Wiring

function bindUi() {
  $('login-form').addEventListener('submit', login);
  $('btn-logout').addEventListener('click', logout);
  window.addEventListener('hashchange', route);
  $('fleet-table').tBodies[0].addEventListener('click', onFleetClick);
  $('fleet-filter').addEventListener('input', (e) => {
    state.filter = e.target.value;
    state.fleetPage = 0;
    markDirty('fleet');
  });
  $('fleet-prev').addEventListener('click', () => { state.fleetPage -= 1; markDirty('fleet'); });
  $('fleet-next').addEventListener('click', () => { state.fleetPage += 1; markDirty('fleet'); });
  $('btn-start').addEventListener('click', () => commandClicked('start_mission'));
  $('btn-hover').addEventListener('click', () => commandClicked('hover'));
  $('btn-resume').addEventListener('click', () => commandClicked('resume'));
  $('btn-land').addEventListener('click', () => commandClicked('land'));
}

boot();
