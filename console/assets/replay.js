// DreamFly console: a past flight replayed from its recording (#/flight/<name>). A slider over
// the flight's telemetry moves one clock; the map, status, camera frame, decision and p_stop
// cursor show what was true at that moment. Play advances it at the recorded pace (4× faster).
// Loaded before app.js; uses its helpers at call time.
'use strict';

const REPLAY_SPEEDUP = 4;

const replay = {
  name: null,
  timeline: null,
  index: 0,
  timer: null,
};

async function openReplay(name) {
  if (replay.name === name && replay.timeline) {
    renderReplay();
    return;
  }
  closeReplay();
  replay.name = name;
  replay.timeline = null;
  setText($('replay-name'), name);
  setText($('replay-error'), 'loading…');
  let res;
  try {
    res = await authed(`/api/flights/${encodeURIComponent(name)}`);
  } catch (err) {
    if (!(err instanceof Unauthorized)) setText($('replay-error'), 'console unreachable');
    return;
  }
  if (replay.name !== name) return;  // the operator moved on meanwhile
  if (!res.ok) {
    setText($('replay-error'), errorText(res));
    return;
  }
  setText($('replay-error'), res.data.telemetry.length ? '' : 'This recording has no telemetry.');
  replay.timeline = res.data;
  replay.index = 0;
  const slider = $('replay-slider');
  slider.max = String(Math.max(0, res.data.telemetry.length - 1));
  slider.value = '0';
  renderReplay();
}

function closeReplay() {
  stopReplay();
  replay.name = null;
  replay.timeline = null;
}

function stopReplay() {
  clearTimeout(replay.timer);
  replay.timer = null;
  setText($('replay-play'), 'Play');
}

function playReplay() {
  const t = replay.timeline;
  if (!t || replay.index >= t.telemetry.length - 1) return stopReplay();
  const now = t.telemetry[replay.index].time_ms;
  const next = t.telemetry[replay.index + 1].time_ms;
  replay.timer = setTimeout(() => {
    seekReplay(replay.index + 1);
    playReplay();
  }, Math.min(2000, Math.max(10, (next - now) / REPLAY_SPEEDUP)));
}

function seekReplay(index) {
  replay.index = index;
  $('replay-slider').value = String(index);
  renderReplay();
}

// The last element of `list` whose time_ms is at most `time` (lists are in time order).
function lastAt(list, time) {
  let found = null;
  for (const item of list) {
    if (item.time_ms > time) break;
    found = item;
  }
  return found;
}

function renderReplay() {
  const t = replay.timeline;
  if (!t || !t.telemetry.length) return;
  const point = t.telemetry[Math.min(replay.index, t.telemetry.length - 1)];
  const start = t.telemetry[0].time_ms;
  setText($('replay-name'), `${t.uav} · ${t.episode || ''}`);
  setText($('replay-instruction'), text(t.instruction));
  statusBadge($('replay-status'), point.status);
  setText($('replay-reason'), point.reason || '');
  setText($('replay-clock'),
    `${fmt((point.time_ms - start) / 1000, 1)} s · step ${point.step} · altitude ${fmt(point.pose.z)} m · ${new Date(point.time_ms).toLocaleTimeString()}`);

  const trail = t.telemetry.slice(0, replay.index + 1).map((p) => [p.pose.x, p.pose.y]);
  const first = t.telemetry[0].pose;
  drawMap($('replay-map'), {
    world: t.world,
    uavs: [{ uav: t.uav, pose: point.pose, trail, start: [first.x, first.y], goal: t.goal, status: point.status }],
    redraw: renderReplay,
  });

  const decision = lastAt(t.decisions, point.time_ms);
  const box = $('replay-chunk');
  if (decision) {
    box.replaceChildren(...decision.chunk.map((name, i) => actionCard(name, i)));
    setText($('replay-decision'),
      `step ${decision.step}: p_stop ${fmt(decision.p_stop, 3)} (η ${fmt(decision.threshold, 2)}), ${decision.termination === 'none' ? 'flying on' : `ended by ${decision.termination}`}, round trip ${fmt(decision.round_trip_ms)} ms`);
  } else {
    box.replaceChildren();
    setText($('replay-decision'), 'No decision yet at this moment.');
  }
  drawPstop($('replay-pstop'), t.decisions, decision ? decision.step : undefined);

  let frame = -1;
  t.camera_ms.forEach((ms, i) => { if (ms <= point.time_ms) frame = i; });
  const img = $('replay-camera');
  img.hidden = frame < 0;
  if (frame >= 0) {
    const src = `/api/flights/${encodeURIComponent(t.name)}/camera/${frame}`;
    if (img.getAttribute('src') !== src) img.setAttribute('src', src);
  }

  $('replay-commands').replaceChildren(...t.commands.map((c) => {
    const item = el('li', c.time_ms <= point.time_ms ? 'notice' : 'notice muted');
    item.append(el('span', 'muted', `${fmt((c.time_ms - start) / 1000, 1)} s`), ' ', el('strong', '', c.operator), ` ${c.command}`);
    return item;
  }));
}

function bindReplay() {
  $('replay-slider').addEventListener('input', (e) => {
    stopReplay();
    seekReplay(Number(e.target.value));
  });
  $('replay-play').addEventListener('click', () => {
    if (replay.timer) return stopReplay();
    const t = replay.timeline;
    if (t && replay.index >= t.telemetry.length - 1) seekReplay(0);
    setText($('replay-play'), 'Pause');
    playReplay();
  });
}
