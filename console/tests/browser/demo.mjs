// Starts `dreamfly demo --keep-open` on free ports with a fresh token (with its console, or a
// `dreamfly console` process of its own), and launches Debian's Chromium the way this machine
// allows (no sandbox as root, no background networking).
import { createServer } from 'node:net';
import { randomBytes } from 'node:crypto';
import { mkdirSync, readFileSync, writeFileSync } from 'node:fs';
import { join } from 'node:path';

async function freePort() {
  return new Promise((resolve, reject) => {
    const s = createServer();
    s.unref();
    s.on('error', reject);
    s.listen(0, '127.0.0.1', () => {
      const { port } = s.address();
      s.close(() => resolve(port));
    });
  });
}

// Runs `bin args` until `pattern` shows in its output; stop() is Ctrl-C, which must end it
// cleanly (exit code 0 within 20 s).
async function started(spawn, what, args, pattern) {
  const bin = process.env.DREAMFLY_BIN || 'target/debug/dreamfly';
  const child = spawn(bin, args, { stdio: ['ignore', 'pipe', 'pipe'] });
  let log = '';
  child.stdout.on('data', (d) => { log += d; });
  child.stderr.on('data', (d) => { log += d; });
  const exited = new Promise((resolve) => child.on('exit', (code, signal) => resolve({ code, signal })));
  const match = await new Promise((resolve, reject) => {
    const timer = setTimeout(() => reject(new Error(`${what} did not start in 120 s:\n${log}`)), 120000);
    const look = () => {
      const m = log.match(pattern);
      if (m) { clearTimeout(timer); resolve(m); }
    };
    child.stdout.on('data', look);
    exited.then(({ code }) => { clearTimeout(timer); reject(new Error(`${what} exited (${code}) early:\n${log}`)); });
  });
  return {
    match,
    pid: child.pid,
    log: () => log,
    async stop() {
      child.kill('SIGINT');
      const timer = setTimeout(() => child.kill('SIGKILL'), 20000);
      const { code, signal } = await exited;
      clearTimeout(timer);
      if (code !== 0) throw new Error(`${what} did not shut down cleanly (code ${code}, signal ${signal}):\n${log.slice(-4000)}`);
      console.log(`ok - ${what} shut down cleanly on Ctrl-C`);
    },
  };
}

// The demo with its console (`console: false`: none, for `startConsole`).
export async function startDemo({ spawn, out, paceMs = 400, console = true }) {
  const [zenohPort, consolePort] = [await freePort(), console ? await freePort() : 0];
  const token = randomBytes(16).toString('hex');
  const args = ['demo', '--keep-open', '--port', String(zenohPort), '--console-port', String(consolePort),
    '--token', token, '--pace-ms', String(paceMs), '--out-dir', out];
  const run = await started(spawn, 'demo', args, console ? /console: (http:\/\/\S+)/ : /UAVs taking off/);
  return { url: console ? run.match[1] : null, token, zenoh: `tcp/127.0.0.1:${zenohPort}`, log: run.log, stop: run.stop };
}

// A `dreamfly console` process of its own on the demo's Zenoh network and token, so that its
// CPU can be read apart from the cloud's: cpuSeconds() is its user + system time so far.
export async function startConsole({ spawn, demo, out }) {
  const port = await freePort();
  mkdirSync(out, { recursive: true });
  const config = join(out, 'console.toml');
  writeFileSync(config, [
    'fleet = "demo"', `http = "127.0.0.1:${port}"`,
    '[[operator]]', 'name = "operator"', `token = "${demo.token}"`,
    '[zenoh]', 'mode = "peer"', `connect = ["${demo.zenoh}"]`, ''].join('\n'));
  const run = await started(spawn, 'console', ['console', '--config', config], /console for fleet demo on (http:\/\/\S+)/);
  return {
    url: run.match[1].replace(/\/?$/, '/'),
    stop: run.stop,
    cpuSeconds() {
      // /proc/<pid>/stat: utime and stime are fields 14 and 15, in clock ticks (100 per second).
      const fields = readFileSync(`/proc/${run.pid}/stat`, 'utf8').split(') ')[1].split(' ');
      return (Number(fields[11]) + Number(fields[12])) / 100;
    },
  };
}

export async function launch(chromium) {
  return chromium.launch({
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-background-networking', '--disable-quic',
      '--no-first-run', '--disable-component-update', '--disable-sync'],
  });
}
