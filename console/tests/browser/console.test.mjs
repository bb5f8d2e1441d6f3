// The operator console in headless Chromium against a real `dreamfly demo`: log in, see the
// UAVs fly on the fleet map, open one, see its chunk, memory slots, numbers and stop
// probability update live, command a hover, see the edge acknowledge it and the status change,
// resume; the LiteStop alert raised and acknowledged; land, a new mission, and a replay of
// the recorded first flight. Screenshots go to $ARTIFACTS (default out/console-test). Run from
// the repository root:
//   DREAMFLY_BIN=target/debug/dreamfly node console/tests/browser/console.test.mjs
import { chromium } from 'playwright-core';
import { spawn } from 'node:child_process';
import { createServer } from 'node:http';
import { mkdirSync } from 'node:fs';
import { join } from 'node:path';
import { startDemo, launch } from './demo.mjs';

const artifacts = process.env.ARTIFACTS || 'out/console-test';
mkdirSync(artifacts, { recursive: true });

function check(cond, what) {
  if (!cond) throw new Error(`check failed: ${what}`);
  console.log(`ok - ${what}`);
}

const demo = await startDemo({ spawn, out: join(artifacts, 'demo') });
let browser;
try {
  browser = await launch(chromium);
  const context = await browser.newContext({ viewport: { width: 1400, height: 1000 } });
  const page = await context.newPage();
  const errors = [];
  page.on('pageerror', (e) => errors.push(e.message));

  await page.goto(demo.url);
  await page.fill('#login-token', 'wrong-token-wrong-token-wrong');
  await page.click('#login-button');
  await page.waitForFunction(() => document.querySelector('#login-error').textContent.trim() !== '');
  check(await page.isVisible('#login-view'), 'a wrong token is refused and the login stays');

  await page.fill('#login-token', demo.token);
  await page.click('#login-button');
  await page.waitForSelector('#fleet-table tbody tr[data-uav="uav2"]', { timeout: 20000 });
  check((await page.textContent('#operator-name')).includes('operator'), 'logged in as the operator');
  await page.waitForSelector('#fleet-table .status-FLYING', { timeout: 20000 });
  check((await page.$$('#fleet-table tbody tr')).length === 3, 'the fleet page lists the 3 demo UAVs');
  await page.waitForFunction(() => document.querySelector('#ws-state').textContent === 'live');
  // The fleet map: the 3 UAVs, each over its city's top-down map, with start and goal.
  await page.waitForFunction(() => document.querySelectorAll('#fleet-maps .uav-marker').length === 3, null, { timeout: 20000 });
  check((await page.$$('#fleet-maps image.map-image')).length === 3, 'the fleet map draws the 3 UAVs, each over its city map');
  check((await page.$$('#fleet-maps .marker-goal')).length === 3 && (await page.$$('#fleet-maps .marker-start')).length === 3,
    'each UAV has its start and goal marked');
  await page.waitForTimeout(1500);  // a few steps of trail
  await page.screenshot({ path: join(artifacts, 'fleet.png'), fullPage: true });

  await page.click('#fleet-maps .uav-marker[data-uav="uav0"] polygon');
  await page.waitForFunction(() => location.hash === '#/uav/uav0');
  check(true, 'clicking a UAV on the fleet map opens its page');
  await page.waitForSelector('#chunk .action.executed', { timeout: 20000 });
  const planned = await page.$$('#chunk .action.planned');
  check(planned.length === 3, 'the chunk shows 1 executed + 3 planned actions (K = 4)');
  check((await page.$$('#memory .slot')).length === 16, 'the 16 memory slots are drawn');
  const step0 = Number(await page.textContent('#uav-step'));
  const events0 = await page.evaluate(() => document.querySelectorAll('#pstop polyline').length);
  check(events0 >= 1, 'the stop-probability timeline has a line');
  await page.waitForFunction((s) => Number(document.querySelector('#uav-step').textContent) >= s + 3, step0, { timeout: 30000 });
  check(true, 'the UAV page updates live (step advanced by 3)');
  await page.waitForSelector('#memory .slot.valid img', { timeout: 30000 });
  check(true, 'a valid memory slot shows its anchor crop');
  await page.waitForFunction(() => { const i = document.querySelector('#camera'); return i.complete && i.naturalWidth > 0; }, null, { timeout: 20000 });
  check(true, 'the camera frame is shown');
  check(/^\d\.\d+$/.test((await page.textContent('#pstop-value')).trim()), 'p_stop is shown as a number');
  const altitude = parseFloat(await page.textContent('#num-altitude'));
  check(altitude > 0 && /m\/s$/.test(await page.textContent('#num-speed')) && /°$/.test(await page.textContent('#num-heading')),
    `altitude (${altitude} m), speed and heading are shown`);
  check((await page.$$('#plot-altitude polyline')).length === 1, 'altitude is plotted over time');
  const battery = await page.textContent('#num-battery');
  check(/^\d+ % \(modelled\)$/.test(battery), `the simulated battery is shown as modelled (${battery})`);
  check(/^heard \d/.test(await page.textContent('#num-link')), 'the link age is shown');
  await page.evaluate(() => window.scrollTo(0, document.body.scrollHeight));
  const land = await page.$('#btn-land');
  const box = await land.boundingBox();
  check(box && box.y >= 0 && box.y + box.height <= 1000, 'Hover/Land stay in view at the bottom of the page');
  await page.evaluate(() => window.scrollTo(0, 0));
  await page.screenshot({ path: join(artifacts, 'uav.png'), fullPage: true });

  await page.click('#btn-hover');
  await page.waitForSelector('#confirm-dialog:not([hidden])');
  await page.click('#confirm-yes');
  await page.waitForFunction(() => document.querySelector('#command-feedback').textContent.includes('acknowledged'), null, { timeout: 20000 });
  await page.waitForFunction(() => document.querySelector('#uav-status').textContent === 'HOLDING', null, { timeout: 20000 });
  check(true, 'hover is acknowledged by the edge and the status turns HOLDING');
  check((await page.textContent('#uav-reason')) === 'hold ordered by operator', 'the hold says who ordered it');
  check((await page.textContent('#command-feedback')).includes('(sent by operator)'), 'the acknowledgement says who sent the command');
  const held = Number(await page.textContent('#uav-step'));
  await page.waitForTimeout(1500);
  check(Number(await page.textContent('#uav-step')) === held, 'the step does not advance while holding');
  await page.screenshot({ path: join(artifacts, 'uav-holding.png'), fullPage: true });

  await page.click('#btn-resume');
  await page.click('#confirm-yes');
  await page.waitForFunction(() => document.querySelector('#uav-status').textContent !== 'HOLDING', null, { timeout: 20000 });
  check(true, 'resume: the UAV leaves HOLDING');
  await page.waitForFunction(() => document.querySelector('#command-feedback').textContent.includes('acknowledged'), null, { timeout: 20000 });
  check((await page.textContent('#command-feedback')).includes('resuming the mission'), 'resume is acknowledged in the UI');
  check((await page.$$('#command-log li')).length === 2, 'the command log lists the hover and the resume');

  await page.click('#btn-hover');
  await page.click('#confirm-no');
  await page.waitForTimeout(500);
  check((await page.textContent('#uav-status')) !== 'HOLDING', 'a cancelled confirmation sends nothing');

  // uav0's first flight ends by LiteStop (the demo's first route does): an alert is raised,
  // the final state stays, the step is kept.
  await page.waitForFunction(() => document.querySelector('#uav-status').textContent === 'STOPPED', null, { timeout: 60000 });
  const stoppedAt = Number(await page.textContent('#uav-step'));
  await page.waitForTimeout(2500);
  check((await page.textContent('#uav-status')) === 'STOPPED' && Number(await page.textContent('#uav-step')) === stoppedAt && stoppedAt > 0,
    `a finished flight keeps showing STOPPED at its last step (${stoppedAt}), not FLYING or step 0`);
  await page.goto(`${demo.url}#/`);
  await page.waitForSelector('#alerts li.alert[data-alert] .alert-ack-button', { timeout: 20000 });
  const alertText = await page.textContent('#alerts li.alert');
  check(/lite stop/i.test(alertText) && alertText.includes('uav0'), `the LiteStop alert is in the log (${alertText.trim().slice(0, 80)}…)`);
  const badge = await page.textContent('#alerts-badge');
  check(/^\d+ open alerts?$/.test(badge), `the top bar counts the open alerts (${badge})`);
  await page.screenshot({ path: join(artifacts, 'alerts.png'), fullPage: true });
  const open = Number(badge.split(' ')[0]);
  const first = await page.getAttribute('#alerts li.alert', 'data-alert');
  await page.click(`#alerts li.alert[data-alert="${first}"] .alert-ack-button`);
  await page.waitForFunction((id) => document.querySelector(`#alerts li.alert[data-alert="${id}"]`).textContent.includes('acknowledged by operator'), first);
  const after = (await page.isHidden('#alerts-badge')) ? 0 : Number((await page.textContent('#alerts-badge')).split(' ')[0]);
  check(after === open - 1, `acknowledged by the operator: recorded with their name, ${after} open left of ${open}`);

  // Land, then a new mission from the ground: it climbs again, flies, and the map starts afresh.
  await page.goto(`${demo.url}#/uav/uav0`);
  await page.waitForSelector('#map .flown-path');
  const oldPath = await page.evaluate(() => document.querySelector('#map .flown-path').getAttribute('points').split(' ').length);
  await page.click('#btn-land');
  await page.click('#confirm-yes');
  await page.waitForFunction(() => document.querySelector('#uav-status').textContent === 'LANDED', null, { timeout: 20000 });
  check((await page.textContent('#uav-reason')) === 'land ordered by operator' && Number(await page.textContent('#uav-step')) === stoppedAt,
    'Land: LANDED, ordered by the operator, the step still the last one');
  check(parseFloat(await page.textContent('#num-altitude')) === 0, 'the altitude reads 0 m on the ground');
  await page.fill('#mission-instruction', 'Fly forward past the buildings and stop above the square.');
  await page.click('#btn-start');
  await page.click('#confirm-yes');
  await page.waitForFunction(() => document.querySelector('#uav-status').textContent === 'FLYING', null, { timeout: 20000 });
  await page.waitForFunction((end) => {
    const step = Number(document.querySelector('#uav-step').textContent);
    return step >= 3 && step < end;
  }, stoppedAt, { timeout: 30000 });
  check(parseFloat(await page.textContent('#num-altitude')) > 0, 'a mission started after Land takes off again');
  const newPath = await page.evaluate(() => document.querySelector('#map .flown-path')?.getAttribute('points').split(' ').length || 0);
  const served = await page.evaluate(() => fetch('/api/uav/uav0').then((r) => r.json()));
  check(newPath < oldPath && (await page.$$('#map .marker-start')).length === 1 && served.path.length < oldPath,
    `the map shows the new mission's path only (${newPath} points drawn, ${served.path.length} kept; the last flight had ${oldPath})`);
  await page.goto(`${demo.url}#/uav/uav1`);
  await page.waitForFunction(() => document.querySelector('#uav-name').textContent === 'uav1');
  check((await page.inputValue('#mission-instruction')) === '', "another UAV's page does not keep the instruction typed for uav0");

  // Replay uav0's recorded first flight.
  await page.goto(`${demo.url}#/`);
  await page.waitForSelector('#flights-table a[href="#/flight/uav0-demo-0.mcap"]', { timeout: 20000 });
  await page.click('#flights-table a[href="#/flight/uav0-demo-0.mcap"]');
  await page.waitForFunction(() => Number(document.querySelector('#replay-slider').max) > 10, null, { timeout: 20000 });
  const last = Number(await page.$eval('#replay-slider', (s) => s.max));
  await page.$eval('#replay-slider', (s, v) => { s.value = String(v); s.dispatchEvent(new Event('input')); }, last);
  check((await page.textContent('#replay-status')) === 'STOPPED', 'the replay ends where the flight ended: STOPPED');
  check((await page.textContent('#replay-decision')).includes('lite_stop'), 'its last decision is the LiteStop');
  check((await page.$$('#replay-chunk .action')).length === 4, 'the chunk of that moment is drawn');
  await page.waitForFunction(() => { const i = document.querySelector('#replay-camera'); return i.complete && i.naturalWidth > 0; });
  check((await page.$$('#replay-commands li')).length === 2, 'the recorded hover and resume are on the timeline');
  await page.$eval('#replay-slider', (s) => { s.value = '3'; s.dispatchEvent(new Event('input')); });
  check((await page.textContent('#replay-status')) !== 'STOPPED', 'moving the slider back shows an earlier state');
  await page.click('#replay-play');
  await page.waitForFunction(() => Number(document.querySelector('#replay-slider').value) > 4, null, { timeout: 10000 });
  check(true, 'Play advances the replay');
  await page.screenshot({ path: join(artifacts, 'replay.png'), fullPage: true });

  // The whole fleet: hold, then return to launch, each after a confirmation naming how many.
  await page.goto(`${demo.url}#/`);
  await page.click('#fleet-hover');
  check((await page.textContent('#confirm-message')).includes('All 3 UAVs online'), 'a fleet command asks first, naming how many');
  await page.click('#confirm-yes');
  await page.waitForFunction(() => document.querySelector('#fleet-feedback').textContent.startsWith('sent to 3 UAVs'));
  await page.waitForFunction(() => [...document.querySelectorAll('#fleet-table tbody tr .badge')].every((b) => b.textContent === 'HOLDING'),
    null, { timeout: 20000 });
  check(true, 'Hold all: every UAV holds');
  await page.click('#fleet-rtl');
  await page.click('#confirm-yes');
  await page.waitForFunction(() => [...document.querySelectorAll('#fleet-table tbody tr .reason')]
    .every((r) => r.textContent === 'return to launch ordered by operator'), null, { timeout: 20000 });
  check(true, 'Return all to launch: every UAV acknowledges, ordered by the operator');

  // A hostile page on another port of the same host, in the logged-in operator's browser: the
  // cookie goes with its requests (same site), so only the console's origin check stands between.
  const consoleUrl = new URL(demo.url);
  const evil = createServer((_, res) => {
    res.writeHead(200, { 'content-type': 'text/html' });
    res.end('<!doctype html><title>evil</title>');
  });
  await new Promise((resolve) => evil.listen(0, '127.0.0.1', resolve));
  try {
    const before = await page.evaluate(() => fetch('/api/stats').then((r) => r.json()));
    const hostile = await context.newPage();
    await hostile.goto(`http://127.0.0.1:${evil.address().port}/`);
    const got = await hostile.evaluate(async (origin) => {
      const ws = await new Promise((resolve) => {
        let frames = 0;
        const s = new WebSocket(`${origin.replace('http', 'ws')}/ws`);
        s.onmessage = () => { frames += 1; };
        s.onclose = () => resolve({ frames, opened: s.readyState });
        setTimeout(() => { s.close(); resolve({ frames, timeout: true }); }, 5000);
      });
      const post = (path, body) => fetch(`${origin}${path}`, { method: 'POST', mode: 'no-cors', credentials: 'include',
        headers: { 'content-type': 'text/plain' }, body }).then(() => 'sent', (e) => String(e));
      await post('/api/uav/uav1/command', '{"kind":"land"}');
      await post('/api/logout', '');
      let read = 'refused';
      try { await fetch(`${origin}/api/fleet`, { credentials: 'include' }).then((r) => r.json()); read = 'read'; } catch (_) { }
      return { ws, read };
    }, consoleUrl.origin);
    await hostile.close();
    const after = await page.evaluate(() => fetch('/api/stats').then((r) => r.json()));
    check(got.ws.frames === 0, `a foreign page's WebSocket gets no frame (${JSON.stringify(got.ws)})`);
    check(got.read === 'refused', 'a foreign page cannot read the API');
    check(after.forbidden_origin - before.forbidden_origin === 3 && after.commands_sent === before.commands_sent,
      `its WebSocket, command and logout are refused as foreign (${after.forbidden_origin - before.forbidden_origin} refusals, no command sent)`);
    check(await page.evaluate(() => fetch('/api/me').then((r) => r.ok)), 'the operator is still logged in');
  } finally {
    evil.close();
  }

  // 64 UAVs: the 3 flying ones plus 61 synthetic ones at 4 decisions/s each.
  const bin = process.env.DREAMFLY_BIN || 'target/debug/dreamfly';
  const load = spawn(bin, ['console-load', '--connect', demo.zenoh, '--fleet', 'demo', '--uavs', '61', '--rate', '4',
    '--seconds', '40'], { stdio: 'ignore' });
  try {
    await page.goto(`${demo.url}#/`);
    await page.waitForFunction(() => document.querySelector('#fleet-page-info').textContent.includes('of 64'), null, { timeout: 30000 });
    await page.evaluate(() => {
      window.longTasks = [];
      new PerformanceObserver((l) => { for (const e of l.getEntries()) window.longTasks.push(e.duration); })
        .observe({ type: 'longtask', buffered: false });
    });
    const clicked = Date.now();
    await page.click('#fleet-next');
    await page.waitForFunction(() => document.querySelector('#fleet-page-info').textContent.startsWith('21'));
    const reacted = Date.now() - clicked;
    await page.fill('#fleet-filter', 'load-060');
    await page.waitForFunction(() => document.querySelectorAll('#fleet-table tbody tr').length === 1);
    await page.fill('#fleet-filter', '');
    await page.waitForTimeout(5000);
    const long = await page.evaluate(() => window.longTasks);
    const worst = Math.max(0, ...long);
    check(reacted < 1000 && worst < 200,
      `64 UAVs updating: paging reacts in ${reacted} ms, ${long.length} long tasks in 5 s, worst ${worst.toFixed(0)} ms`);
    await page.screenshot({ path: join(artifacts, 'fleet-64.png'), fullPage: true });
  } finally {
    load.kill('SIGINT');
  }

  check(errors.length === 0, `no page errors (${errors.join('; ')})`);
  console.log(`screenshots in ${artifacts}`);
} finally {
  if (browser) await browser.close();
  await demo.stop();
}
