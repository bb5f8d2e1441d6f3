// Starts `dreamfly demo --keep-open` on free ports with a fresh token and launches Debian's
// Chromium the way this machine allows (no sandbox as root, no background networking).
import { createServer } from 'node:net';
import { randomBytes } from 'node:crypto';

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

export async function startDemo({ spawn, out, paceMs = 400 }) {
  const bin = process.env.DREAMFLY_BIN || 'target/debug/dreamfly';
  const [zenohPort, consolePort] = [await freePort(), await freePort()];
  const token = randomBytes(16).toString('hex');
  const args = ['demo', '--keep-open', '--port', String(zenohPort), '--console-port', String(consolePort),
    '--token', token, '--pace-ms', String(paceMs), '--out-dir', out];
  const child = spawn(bin, args, { stdio: ['ignore', 'pipe', 'pipe'] });
  let log = '';
  child.stdout.on('data', (d) => { log += d; });
  child.stderr.on('data', (d) => { log += d; });
  const exited = new Promise((resolve) => child.on('exit', (code, signal) => resolve({ code, signal })));
  const url = await new Promise((resolve, reject) => {
    const timer = setTimeout(() => reject(new Error(`demo did not print its console URL in 120 s:\n${log}`)), 120000);
    const look = () => {
      const m = log.match(/console: (http:\/\/\S+)/);
      if (m) { clearTimeout(timer); resolve(m[1]); }
    };
    child.stdout.on('data', look);
    exited.then(({ code }) => { clearTimeout(timer); reject(new Error(`demo exited (${code}) early:\n${log}`)); });
  });
  return {
    url,
    token,
    zenoh: `tcp/127.0.0.1:${zenohPort}`,
    log: () => log,
    // Ctrl-C must stop everything cleanly: exit code 0 within 20 s.
    async stop() {
      child.kill('SIGINT');
      const timer = setTimeout(() => child.kill('SIGKILL'), 20000);
      const { code, signal } = await exited;
      clearTimeout(timer);
      if (code !== 0) throw new Error(`demo did not shut down cleanly (code ${code}, signal ${signal}):\n${log.slice(-4000)}`);
      console.log('ok - demo shut down cleanly on Ctrl-C');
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
