// What the browser tests share: a static file server on 127.0.0.1 over the repository (the
// page and the fixtures), and Debian's Chromium with WebGPU on, headless, driven by
// puppeteer-core. The Vulkan driver is the environment's (VK_ICD_FILENAMES: Mesa 25's
// lavapipe in CI, see scripts/check-web.sh).
import http from 'node:http';
import fs from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';
import puppeteer from 'puppeteer-core';

export const repo = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '..', '..');

const types = {
  '.html': 'text/html', '.js': 'text/javascript', '.mjs': 'text/javascript', '.css': 'text/css',
  '.wasm': 'application/wasm', '.json': 'application/json', '.safetensors': 'application/octet-stream',
};

// Serves `repo` read-only on a free loopback port; resolves to { url, close }.
export function serve() {
  const server = http.createServer((req, res) => {
    const rel = decodeURIComponent(new URL(req.url, 'http://x').pathname);
    const file = path.join(repo, path.normalize(rel));
    if (!file.startsWith(repo + path.sep) || !fs.existsSync(file) || fs.statSync(file).isDirectory()) {
      res.writeHead(404).end('not found');
      return;
    }
    res.writeHead(200, { 'content-type': types[path.extname(file)] ?? 'application/octet-stream' });
    fs.createReadStream(file).pipe(res);
  });
  return new Promise((resolve) => server.listen(0, '127.0.0.1', () => resolve({
    url: `http://127.0.0.1:${server.address().port}`,
    close: () => new Promise((r) => server.close(r)),
  })));
}

// Chromium with WebGPU on Vulkan, headless, no network but loopback.
export async function launch() {
  const executablePath = process.env.CHROMIUM ?? '/usr/bin/chromium';
  if (!fs.existsSync(executablePath)) {
    throw new Error(`no Chromium at ${executablePath}: apt-get install chromium (or set CHROMIUM)`);
  }
  return puppeteer.launch({
    executablePath,
    headless: true,
    userDataDir: fs.mkdtempSync(path.join(process.env.TMPDIR ?? '/tmp', 'tgraph-chromium-')),
    args: [
      '--no-sandbox', '--enable-unsafe-webgpu', '--enable-features=Vulkan', '--use-vulkan=native',
      '--use-angle=vulkan', '--ignore-gpu-blocklist', '--disable-background-networking',
      '--disable-component-update', '--disable-sync', '--no-first-run', '--disable-quic',
    ],
    env: process.env,
    protocolTimeout: 30 * 60 * 1000,
  });
}

// Opens `url`, forwarding the page's console and errors, and waits until
// `document.body.dataset.state` is 'done' or 'error' (or `timeoutMs` passes).
export async function openAndWait(browser, url, timeoutMs) {
  const page = await browser.newPage();
  page.on('console', (m) => console.log(`  page: ${m.text()}`));
  page.on('pageerror', (e) => console.log(`  page error: ${e.message}`));
  await page.goto(url);
  await page.waitForFunction(
    () => ['done', 'error'].includes(document.body.dataset.state), { timeout: timeoutMs, polling: 500 });
  return page;
}

// Counts and prints checks; `finish` prints the closing line and sets the exit code.
export function checks() {
  let passed = 0, failed = 0;
  return {
    check(ok, what) {
      if (ok) passed += 1; else failed += 1;
      console.log(`${ok ? 'ok' : 'FAIL'} ${what}`);
    },
    finish() {
      console.log(`${passed} passed, ${failed} failed`);
      process.exitCode = failed === 0 && passed > 0 ? 0 : 1;
    },
  };
}
