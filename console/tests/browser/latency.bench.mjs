// Update latency of the console, from a cloud decision to the browser's DOM: `dreamfly demo`
// flies its 3 UAVs, one headless Chromium page per UAV keeps that UAV's page open, and each
// page records, for every decision pushed to it, the time from the cloud's reply (the
// event's time_us) to the render that put its chunk in the DOM. Prints median and p99.
// Run from the repository root:
//   DREAMFLY_BIN=target/release/dreamfly node console/tests/browser/latency.bench.mjs [seconds]
import { chromium } from 'playwright-core';
import { spawn } from 'node:child_process';
import { startDemo, launch } from './demo.mjs';

const seconds = Number(process.argv[2] || 30);
const demo = await startDemo({ spawn, out: 'out/console-bench/demo', paceMs: 150 });
let browser;
try {
  browser = await launch(chromium);
  const pages = [];
  for (const uav of ['uav0', 'uav1', 'uav2']) {
    // A context (window) per page: a background tab would get no animation frames.
    const p = await (await browser.newContext()).newPage();
    await p.goto(demo.url);
    await p.fill('#login-token', demo.token);
    await p.click('#login-button');
    await p.waitForSelector(`#fleet-table tbody tr[data-uav="${uav}"]`, { timeout: 30000 });
    await p.click(`#fleet-table tbody tr[data-uav="${uav}"]`);
    await p.waitForSelector('#chunk .action', { timeout: 30000 });
    pages.push(p);
  }
  // The first decisions after opening a page are not steady state.
  for (const p of pages) await p.evaluate(() => { window.dreamflyMetrics.eventToDomMs.length = 0; window.dreamflyMetrics.receivedToDomMs.length = 0; });
  await new Promise((r) => setTimeout(r, seconds * 1000));
  const samples = [];
  for (const p of pages) samples.push(...await p.evaluate(() => window.dreamflyMetrics.eventToDomMs));
  samples.sort((a, b) => a - b);
  const q = (f) => samples[Math.min(samples.length - 1, Math.floor(f * samples.length))];
  if (samples.length < 20) throw new Error(`only ${samples.length} samples`);
  console.log(`cloud event -> browser DOM over ${seconds} s, 3 UAV pages, ${samples.length} decisions:`);
  console.log(`median ${q(0.5).toFixed(1)} ms, p99 ${q(0.99).toFixed(1)} ms, max ${samples[samples.length - 1].toFixed(1)} ms`);
} finally {
  if (browser) await browser.close();
  await demo.stop();
}
