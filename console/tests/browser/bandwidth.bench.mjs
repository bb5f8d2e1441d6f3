// What a browser receives as the fleet grows: `dreamfly demo` flies its 3 UAVs and
// `dreamfly console-load` adds synthetic ones (telemetry and a decision each per tick, like
// real edges and a cloud), a `dreamfly console` process watches them, one headless Chromium
// window shows the fleet page and another one UAV's page. Prints the WebSocket bytes per
// second each received, for the UAV page the decision -> DOM latency, and the console
// process's CPU. Run from the repository root:
//   DREAMFLY_BIN=target/release/dreamfly node console/tests/browser/bandwidth.bench.mjs [seconds] [synthetic UAVs]
import { chromium } from 'playwright-core';
import { spawn } from 'node:child_process';
import { startDemo, startConsole, launch } from './demo.mjs';

const seconds = Number(process.argv[2] || 20);
const synthetic = Number(process.argv[3] || 61);
const demo = await startDemo({ spawn, out: 'out/console-bench/demo', paceMs: 150, console: false });
const consoleProcess = await startConsole({ spawn, demo, out: 'out/console-bench' });
const bin = process.env.DREAMFLY_BIN || 'target/debug/dreamfly';
const load = spawn(bin, ['console-load', '--connect', demo.zenoh, '--fleet', 'demo', '--uavs', String(synthetic)],
  { stdio: 'ignore' });
let browser;
try {
  browser = await launch(chromium);
  const open = async (uav) => {
    const p = await (await browser.newContext()).newPage();
    const counted = { bytes: 0, frames: 0 };
    p.on('websocket', (ws) => ws.on('framereceived', (f) => {
      counted.bytes += typeof f.payload === 'string' ? Buffer.byteLength(f.payload) : f.payload.length;
      counted.frames += 1;
    }));
    await p.goto(consoleProcess.url);
    await p.fill('#login-token', demo.token);
    await p.click('#login-button');
    await p.waitForSelector('#fleet-table tbody tr[data-uav]', { timeout: 30000 });
    if (uav) {
      await p.goto(`${consoleProcess.url}#/uav/${uav}`);
      await p.waitForSelector('#chunk .action', { timeout: 30000 });
    }
    return { p, counted, uav };
  };
  const pages = [await open(null), await open('load-000')];
  // Wait for the whole fleet, then start counting.
  await pages[0].p.waitForFunction((n) => document.body.innerText.includes(`of ${n}`), 3 + synthetic, { timeout: 30000 });
  for (const { p, counted } of pages) {
    counted.bytes = 0;
    counted.frames = 0;
    await p.evaluate(() => { window.dreamflyMetrics.eventToDomMs.length = 0; window.dreamflyMetrics.receivedToDomMs.length = 0; });
  }
  const cpu0 = consoleProcess.cpuSeconds();
  await new Promise((r) => setTimeout(r, seconds * 1000));
  const cpu = (consoleProcess.cpuSeconds() - cpu0) / seconds;
  console.log(`${3 + synthetic} UAVs (${synthetic} from console-load at 4 decisions/s), ${seconds} s:`);
  console.log(`console process: ${(100 * cpu).toFixed(1)} % of one core`);
  for (const { p, counted, uav } of pages) {
    const kbs = counted.bytes / 1024 / seconds;
    let line = `${uav ? `UAV page (${uav})` : 'fleet page'}: ${kbs.toFixed(1)} KB/s, ${(counted.frames / seconds).toFixed(1)} frames/s`;
    const m = await p.evaluate(() => window.dreamflyMetrics);
    const samples = m.eventToDomMs.slice().sort((a, b) => a - b);
    const inBrowser = m.receivedToDomMs.slice().sort((a, b) => a - b);
    if (samples.length) {
      const q = (list, f) => list[Math.min(list.length - 1, Math.floor(f * list.length))];
      line += `; decision -> DOM median ${q(samples, 0.5).toFixed(1)} ms, p99 ${q(samples, 0.99).toFixed(1)} ms`
        + ` (of which in the browser: median ${q(inBrowser, 0.5).toFixed(1)}, p99 ${q(inBrowser, 0.99).toFixed(1)} ms;`
        + ` ${samples.length} decisions)`;
    }
    console.log(line);
  }
} finally {
  load.kill('SIGINT');
  if (browser) await browser.close();
  await consoleProcess.stop();
  await demo.stop();
}
