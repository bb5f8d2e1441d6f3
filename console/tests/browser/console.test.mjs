// The operator console in headless Chromium against a real `dreamfly demo`: log in, see the
// UAVs fly, open one, see its chunk, memory slots and stop probability update live, command a
// hover, see the edge acknowledge it and the status change, resume. Screenshots go to
// $ARTIFACTS (default out/console-test). Run from the repository root:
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
  await page.screenshot({ path: join(artifacts, 'fleet.png'), fullPage: true });

  await page.click('#fleet-table tbody tr[data-uav="uav0"]');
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
  await page.screenshot({ path: join(artifacts, 'uav.png'), fullPage: true });

  await page.click('#btn-hover');
  await page.waitForSelector('#confirm-dialog:not([hidden])');
  await page.click('#confirm-yes');
  await page.waitForFunction(() => document.querySelector('#command-feedback').textContent.includes('acknowledged'), null, { timeout: 20000 });
  await page.waitForFunction(() => document.querySelector('#uav-status').textContent === 'HOLDING', null, { timeout: 20000 });
  check(true, 'hover is acknowledged by the edge and the status turns HOLDING');
  const held = Number(await page.textContent('#uav-step'));
  await page.waitForTimeout(1500);
  check(Number(await page.textContent('#uav-step')) === held, 'the step does not advance while holding');
  await page.screenshot({ path: join(artifacts, 'uav-holding.png'), fullPage: true });

  await page.click('#btn-resume');
  await page.click('#confirm-yes');
  await page.waitForFunction(() => document.querySelector('#uav-status').textContent !== 'HOLDING', null, { timeout: 20000 });
  check(true, 'resume: the UAV leaves HOLDING');

  await page.click('#btn-hover');
  await page.click('#confirm-no');
  await page.waitForTimeout(500);
  check((await page.textContent('#uav-status')) !== 'HOLDING', 'a cancelled confirmation sends nothing');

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
