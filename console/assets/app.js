// DreamFly operator console, browser side. This file owns everything the browser does: the
// login gate, the hash router (#/ = fleet, #/uav/<name> = one UAV), the WebSocket feed with
// reconnects, the per-UAV state kept in memory, the rendering of both pages, and sending
// operator commands. The server contract it follows is docs/console.md.
'use strict';

const HISTORY_MAX = 300;       // decision events kept for the open UAV
const PATH_MAX = 5000;         // map points kept for the open UAV
const TRAIL_MAX = 400;         // fleet-map trail points kept per UAV
const ALERTS_SHOWN = 100;      // alert rows drawn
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
  trails: new Map(),     // uav name → { episode, points: [[x, y]...] } for the fleet map
  alerts: new Map(),     // alert id → alert, as the server last sent it
  alertsOpenOnly: false,
  flights: null,         // the past-flights list, once fetched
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
  state.trails.clear();
  state.alerts.clear();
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
  loadAlerts();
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

async function loadAlerts() {
  try {
    const res = await authed('/api/alerts');
    if (!res.ok) return;
    for (const a of res.data.alerts) state.alerts.set(a.id, a);
    markDirty('alerts');
  } catch (err) {
    if (!(err instanceof Unauthorized)) console.warn('alerts load failed', err);
  }
}

function openDetail(uav) {
  state.detail = { uav, episode: null, events: [], path: [], goal: null, cameraSeq: 0, series: [], commands: [] };
  state.pending = null;
  $('command-feedback').textContent = '';
  $('mission-instruction').value = '';  // an instruction typed for one UAV is not for the next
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
  const { summary, events, path, goal, series, commands } = res.data;
  const lastTime = events.length ? events[events.length - 1].time_us : -Infinity;
  detail.events = events.concat(detail.events.filter((e) => e.time_us > lastTime)).slice(-HISTORY_MAX);
  detail.path = path.map(([x, y]) => [x, y]).slice(-PATH_MAX);
  detail.goal = goal;
  detail.episode = summary.episode;
  const lastSample = series.length ? series[series.length - 1].time_ms : -Infinity;
  detail.series = series.concat(detail.series.filter((p) => p.time_ms > lastSample)).slice(-PATH_MAX);
  detail.commands = commands;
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
  loadAlerts();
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
    case 'batch':
      for (const f of frame.frames) handleFrame(f);
      break;
    case 'alert':
      state.alerts.set(frame.alert.id, frame.alert);
      markDirty('alerts');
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
  extendTrail(summary);
  markDirty('fleet');
  const detail = state.detail;
  if (!detail || detail.uav !== summary.uav) return;
  if (detail.episode !== summary.episode) {
    // A new mission: the old one's path, decisions and plots are not this flight's.
    detail.episode = summary.episode;
    detail.path = [];
    detail.events = [];
    detail.series = [];
    detail.goal = summary.goal;
    markDirty('events');
  }
  if (summary.pose) extendPath(detail, summary.pose);
  extendSeries(detail, summary);
  noteCommand(detail, summary.last_command);
  checkAck(summary);
  markDirty('summary');
}

// The fleet map's trail of a UAV: its positions in the current episode.
function extendTrail(summary) {
  let trail = state.trails.get(summary.uav);
  if (!trail || trail.episode !== summary.episode) {
    trail = { episode: summary.episode, points: [] };
    state.trails.set(summary.uav, trail);
  }
  if (summary.pose) pushPoint(trail.points, summary.pose, 0.5, TRAIL_MAX);
}

function extendSeries(detail, s) {
  const time = s.last_seen_ms;
  const last = detail.series[detail.series.length - 1];
  if (last && last.time_ms >= time) return;
  detail.series.push({ time_ms: time, altitude_m: s.pose.z, speed_mps: s.speed_mps, latency_ms: s.last_latency_ms });
  if (detail.series.length > PATH_MAX) detail.series.shift();
}

// The command log: a command is added once, and updated in place when its ack arrives.
function noteCommand(detail, command) {
  if (!command) return;
  const i = detail.commands.findIndex((c) => c.id === command.id);
  if (i >= 0) detail.commands[i] = command;
  else detail.commands.push(command);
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
  detail.liveEvent = { event, receivedMs: Date.now() };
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
  // Missed frames may include summaries, events and alerts: fetch the truth again.
  loadFleet();
  loadAlerts();
  if (state.detail) loadDetail();
}

function extendPath(detail, pose) {
  pushPoint(detail.path, pose, 0.05, PATH_MAX);
}

// Adds the pose's (x, y) to `points` when it moved at least `minMove` metres (telemetry
// repeats the pose while hovering; only movement adds a point), keeping the last `max`.
function pushPoint(points, pose, minMove, max) {
  const last = points[points.length - 1];
  if (last && Math.hypot(pose.x - last[0], pose.y - last[1]) < minMove) return;
  points.push([pose.x, pose.y]);
  if (points.length > max) points.shift();
}

// ---------------------------------------------------------------------------------------
// Router

function route() {
  if (!state.operator) return;  // enterApp routes once logged in
  const match = /^#\/uav\/(.+)$/.exec(location.hash);
  const flight = /^#\/flight\/(.+)$/.exec(location.hash);
  if (flight) {
    state.route = { page: 'flight', name: decodeURIComponent(flight[1]) };
    state.detail = null;
    sendWatch();
    openReplay(state.route.name);
  } else if (match) {
    const uav = decodeURIComponent(match[1]);
    state.route = { page: 'uav', uav };
    // Watch first, then fetch the history: a decision in between is then sent, not lost.
    sendWatch();
    if (!state.detail || state.detail.uav !== uav) openDetail(uav);
  } else {
    const wasFleet = state.route.page === 'fleet';
    state.route = { page: 'fleet' };
    state.detail = null;
    sendWatch();
    // A UAV's page gets no other UAV's summaries: catch up on the fleet.
    if (!wasFleet) loadFleet();
    loadFlights();
  }
  if (state.route.page !== 'flight') closeReplay();
  $('fleet-page').hidden = state.route.page !== 'fleet';
  $('uav-page').hidden = state.route.page !== 'uav';
  $('flight-page').hidden = state.route.page !== 'flight';
  markDirty('fleet', 'summary', 'events', 'camera', 'alerts');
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
  if (parts.has('alerts')) renderAlertsBadge();
  if (state.route.page === 'fleet') {
    if (parts.has('fleet')) {
      renderFleet();
      renderFleetMaps();
    }
    if (parts.has('alerts')) renderAlerts();
    if (parts.has('flights')) renderFlights();
    return;
  }
  if (!state.detail) return;
  if (parts.has('summary')) {
    renderUavHead();
    renderNumbers();
    renderPlots();
    renderCommandLog();
  }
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

// The console's update-latency benchmarks (console/tests/browser/*.bench.mjs) read these: for
// each decision that arrived live, cloud reply time -> its chunk in the DOM, and the part of
// it from the WebSocket frame's arrival, in ms. Cloud, console and browser share one clock
// only on one machine; elsewhere the first is skewed.
window.dreamflyMetrics = { eventToDomMs: [], receivedToDomMs: [] };

function measureEventToDom() {
  const detail = state.detail;
  const live = detail && detail.liveEvent;
  if (!live) return;
  detail.liveEvent = null;
  const now = Date.now();
  const m = window.dreamflyMetrics;
  m.eventToDomMs.push(now - live.event.time_us / 1000);
  m.receivedToDomMs.push(now - live.receivedMs);
  if (m.eventToDomMs.length > 100000) {
    m.eventToDomMs.shift();
    m.receivedToDomMs.shift();
  }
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
  const all = state.detail.events;
  const last = all[all.length - 1];
  setText($('pstop-value'), fmt(last ? last.p_stop : currentSummary()?.p_stop, 3));
  // Steps restart with each episode, so the timeline shows the current one only.
  drawPstop($('pstop'), last ? all.filter((e) => e.episode === last.episode) : []);
}

// p_stop over the steps of `events` ({ step, p_stop, threshold, termination }), with η, the
// terminations, and a cursor at step `cursor` when given (the replay's position).
function drawPstop(svg, events, cursor) {
  const last = events[events.length - 1];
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
  if (typeof cursor === 'number') {
    nodes.push(svgEl('line', { x1: x(cursor), x2: x(cursor), y1: y(1), y2: y(0), class: 'cursor' }));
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

function renderMap() {
  const detail = state.detail;
  const s = currentSummary();
  const pose = s?.pose || latestEvent()?.pose || null;
  const goal = s?.goal || detail.goal;
  drawMap($('map'), {
    world: s?.world,
    uavs: [{ uav: detail.uav, pose, trail: detail.path, start: s?.start, goal, status: s?.status }],
    redraw: () => markDirty('summary'),
  });
}

// --- numbers and plots over time

function compass(yaw) {
  // Yaw is counter-clockwise from east; a heading is clockwise from north.
  const deg = ((90 - (yaw * 180) / Math.PI) % 360 + 360) % 360;
  return `${deg.toFixed(0)}°`;
}

function renderNumbers() {
  const s = currentSummary();
  if (!s) return;
  const p = s.pose;
  setText($('num-altitude'), `${fmt(p.z)} m`);
  setText($('num-position'), `${fmt(p.x)}, ${fmt(p.y)} m`);
  setText($('num-speed'), s.speed_mps === null || s.speed_mps === undefined ? '—' : `${fmt(s.speed_mps)} m/s`);
  setText($('num-heading'), compass(p.yaw || 0));
  setText($('num-mode'), text(s.mode));
  const b = s.battery;
  setText($('num-battery'), !b ? 'not reported'
    : [b.percent === null ? null : `${fmt(b.percent, 0)} %`, b.voltage_v === null ? null : `${fmt(b.voltage_v, 2)} V`]
      .filter(Boolean).join(' · ') + (b.modelled ? ' (modelled)' : ''));
  renderLinkAge();
  setText($('num-misses'), text(s.consecutive_misses));
  setText($('num-collisions'), text(s.collisions));
}

// How long since the UAV was last heard from, kept current between messages.
function renderLinkAge() {
  const s = state.detail && currentSummary();
  if (!s) return;
  const age = Math.max(0, (Date.now() - s.last_seen_ms) / 1000);
  const rtt = s.last_latency_ms === null || s.last_latency_ms === undefined ? '' : ` · plan ${fmt(s.last_latency_ms, 0)} ms`;
  setText($('num-link'), `${s.online ? 'heard' : 'OFFLINE, last heard'} ${fmt(age, 1)} s ago${rtt}`);
}
setInterval(() => { if (state.route.page === 'uav') renderLinkAge(); }, 1000);

function renderPlots() {
  const series = state.detail.series;
  lineChart($('plot-altitude'), series.map((p) => [p.time_ms, p.altitude_m]), 'm');
  lineChart($('plot-latency'), series.filter((p) => typeof p.latency_ms === 'number').map((p) => [p.time_ms, p.latency_ms]), 'ms');
}

// A line over time with its range labelled; x is wall-clock ms.
function lineChart(svg, points, unit) {
  const [, , w, h] = svg.getAttribute('viewBox').split(' ').map(Number);
  const pad = { left: 40, right: 8, top: 8, bottom: 18 };
  const nodes = [svgEl('rect', { x: pad.left, y: pad.top, width: w - pad.left - pad.right, height: h - pad.top - pad.bottom, class: 'plot-bg' })];
  if (points.length < 2) {
    nodes.push(svgEl('text', { x: w / 2, y: h / 2, class: 'axis-label', 'text-anchor': 'middle' }, 'not enough data yet'));
    svg.replaceChildren(...nodes);
    return;
  }
  const t0 = points[0][0], t1 = points[points.length - 1][0];
  const vs = points.map((p) => p[1]);
  let lo = Math.min(...vs), hi = Math.max(...vs);
  if (hi - lo < 1e-6) { lo -= 1; hi += 1; }
  const x = (t) => pad.left + ((t - t0) / Math.max(1, t1 - t0)) * (w - pad.left - pad.right);
  const y = (v) => pad.top + (1 - (v - lo) / (hi - lo)) * (h - pad.top - pad.bottom);
  nodes.push(
    svgEl('polyline', { class: 'series-line', points: points.map(([t, v]) => `${x(t).toFixed(1)},${y(v).toFixed(1)}`).join(' ') }),
    svgEl('text', { x: pad.left - 4, y: y(hi) + 4, class: 'axis-label', 'text-anchor': 'end' }, `${fmt(hi, 0)}`),
    svgEl('text', { x: pad.left - 4, y: y(lo) + 4, class: 'axis-label', 'text-anchor': 'end' }, `${fmt(lo, 0)}`),
    svgEl('text', { x: pad.left, y: h - 4, class: 'axis-label' }, `${fmt((t1 - t0) / 1000, 0)} s shown, ${unit}`));
  svg.replaceChildren(...nodes);
}

function renderCommandLog() {
  const rows = state.detail.commands.slice().reverse().map((c) => {
    const item = el('li', 'notice');
    const what = c.instruction ? `${c.command} “${truncate(c.instruction, 60)}”` : c.command;
    const answer = c.ack ? `${c.ack.accepted ? 'acknowledged' : 'refused'}: ${c.ack.message}` : 'waiting for the edge';
    item.append(el('span', 'muted', new Date(c.time_ms).toLocaleTimeString()), ' ',
      el('strong', '', c.operator), ` ${what} — `, el('span', c.ack ? (c.ack.accepted ? 'ok' : 'error') : 'muted', answer));
    return item;
  });
  $('command-log').replaceChildren(...rows);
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
  return_to_launch: 'Return to launch: end the mission and fly back to the take-off point?',
};

const FLEET_COMMAND_TEXT = {
  hover: 'hold its position',
  land: 'LAND where it is',
  return_to_launch: 'end its mission and return to launch',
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
  state.pending = { uav, id: res.data.id, operator: state.operator };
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
  const by = summary.last_command && summary.last_command.id === ack.command_id ? summary.last_command.operator : pending.operator;
  showFeedback(`${ack.accepted ? 'acknowledged' : 'refused'} (sent by ${by}): ${ack.message}`, ack.accepted ? 'ok' : 'error');
}

// One command to every UAV online, after a confirmation that says how many it reaches.
async function fleetCommandClicked(kind) {
  const online = [...state.summaries.values()].filter((s) => s.online).length;
  if (!online) {
    setText($('fleet-feedback'), 'No UAV online.');
    return;
  }
  if (!(await confirmDialog(`All ${online} UAVs online will ${FLEET_COMMAND_TEXT[kind]}. Send to the whole fleet?`))) return;
  setText($('fleet-feedback'), 'sending…');
  let res;
  try {
    res = await authed('/api/fleet/command', { method: 'POST', body: { kind } });
  } catch (err) {
    if (!(err instanceof Unauthorized)) setText($('fleet-feedback'), 'error: console unreachable');
    return;
  }
  if (res.status !== 202) {
    setText($('fleet-feedback'), `error: ${errorText(res)}`);
    return;
  }
  const sent = Object.keys(res.data.ids).length;
  const failed = res.data.failed.length ? `, not sent to ${res.data.failed.join(', ')}` : '';
  const offline = res.data.offline.length ? `, ${res.data.offline.length} offline skipped` : '';
  setText($('fleet-feedback'), `sent to ${sent} UAVs${failed}${offline}; each UAV's page shows its acknowledgement`);
}

// ---------------------------------------------------------------------------------------
// Fleet map: one map per world (a city's map image, or the metre grid for UAVs on none).

function renderFleetMaps() {
  const groups = new Map();
  for (const s of [...state.summaries.values()].sort((a, b) => a.uav.localeCompare(b.uav))) {
    const world = s.world || '';
    if (!groups.has(world)) groups.set(world, []);
    groups.get(world).push({
      uav: s.uav, pose: s.pose, trail: state.trails.get(s.uav)?.points || [], start: s.start, goal: s.goal, status: s.status,
    });
  }
  const box = $('fleet-maps');
  const keep = new Set();
  for (const [world, uavs] of groups) {
    const id = `fleet-map-${world || 'grid'}`;
    keep.add(id);
    let figure = box.querySelector(`figure[data-map="${CSS.escape(id)}"]`);
    if (!figure) {
      figure = el('figure', 'fleet-map');
      figure.dataset.map = id;
      const svg = svgEl('svg', { viewBox: '0 0 420 420', role: 'img', 'aria-label': `map of ${world || 'the grid'}` });
      figure.append(svg, el('figcaption', 'muted'));
      box.append(figure);
    }
    setText(figure.querySelector('figcaption'), `${world || 'no map: grid in metres'} · ${uavs.length} UAV${uavs.length === 1 ? '' : 's'}`);
    drawMap(figure.querySelector('svg'), {
      world: world || null, uavs, redraw: () => markDirty('fleet'),
      onClick: (uav) => { location.hash = `#/uav/${encodeURIComponent(uav)}`; },
    });
  }
  for (const figure of [...box.children]) if (!keep.has(figure.dataset.map)) figure.remove();
}

// ---------------------------------------------------------------------------------------
// Alerts

function openAlerts() {
  return [...state.alerts.values()].filter((a) => !a.acked_by);
}

function renderAlertsBadge() {
  const open = openAlerts();
  const warnings = open.filter((a) => a.severity === 'warning').length;
  const badge = $('alerts-badge');
  badge.hidden = open.length === 0;
  badge.classList.toggle('warning', warnings > 0);
  setText(badge, `${open.length} open alert${open.length === 1 ? '' : 's'}`);
}

function renderAlerts() {
  const all = [...state.alerts.values()].sort((a, b) => b.id - a.id);
  const shown = (state.alertsOpenOnly ? all.filter((a) => !a.acked_by) : all).slice(0, ALERTS_SHOWN);
  $('alerts-none').hidden = shown.length > 0;
  $('alerts').replaceChildren(...shown.map(alertRow));
}

function alertRow(a) {
  const item = el('li', `alert alert-${a.severity}${a.acked_by ? ' acked' : ''}`);
  item.dataset.alert = a.id;
  const uav = el('a', 'alert-uav', a.uav);
  uav.href = `#/uav/${encodeURIComponent(a.uav)}`;
  item.append(el('span', 'muted', new Date(a.time_ms).toLocaleTimeString()), ' ', uav, ' ',
    el('span', 'alert-kind', a.kind.replace(/_/g, ' ')), ' ', el('span', 'alert-message', a.message), ' ');
  if (a.acked_by) {
    item.append(el('span', 'muted alert-ack', `acknowledged by ${a.acked_by} at ${new Date(a.acked_ms).toLocaleTimeString()}`));
  } else {
    const button = el('button', 'small alert-ack-button', 'Acknowledge');
    button.type = 'button';
    button.addEventListener('click', () => ackAlert(a.id));
    item.append(button);
  }
  return item;
}

async function ackAlert(id) {
  try {
    const res = await authed(`/api/alerts/${id}/ack`, { method: 'POST' });
    if (res.ok) {
      state.alerts.set(res.data.id, res.data);
      markDirty('alerts');
    }
  } catch (err) {
    if (!(err instanceof Unauthorized)) console.warn('ack failed', err);
  }
}

// ---------------------------------------------------------------------------------------
// Past flights

async function loadFlights() {
  try {
    const res = await authed('/api/flights');
    if (!res.ok) return;
    state.flights = res.data;
    markDirty('flights');
  } catch (err) {
    if (!(err instanceof Unauthorized)) console.warn('flights load failed', err);
  }
}

function renderFlights() {
  const data = state.flights;
  const rows = (data?.flights || []).map((f) => {
    const tr = el('tr');
    tr.dataset.flight = f.name;
    const link = el('a', '', f.name);
    link.href = `#/flight/${encodeURIComponent(f.name)}`;
    const name = el('td', 'name');
    name.append(link);
    tr.append(name, el('td', '', new Date(f.modified_ms).toLocaleString()), el('td', 'num', `${fmt(f.bytes / 1024, 0)} KB`));
    return tr;
  });
  $('flights-table').tBodies[0].replaceChildren(...rows);
  setText($('flights-none'), !data ? 'loading…'
    : data.configured === false ? 'This console has no recordings directory.'
      : rows.length ? '' : 'No flight recorded yet.');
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
  $('btn-rtl').addEventListener('click', () => commandClicked('return_to_launch'));
  $('fleet-hover').addEventListener('click', () => fleetCommandClicked('hover'));
  $('fleet-land').addEventListener('click', () => fleetCommandClicked('land'));
  $('fleet-rtl').addEventListener('click', () => fleetCommandClicked('return_to_launch'));
  $('flights-refresh').addEventListener('click', loadFlights);
  $('alerts-open-only').addEventListener('change', (e) => { state.alertsOpenOnly = e.target.checked; markDirty('alerts'); });
  bindReplay();
}

boot();
