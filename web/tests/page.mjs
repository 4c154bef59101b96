// Opens web/index.html in headless Chromium with `?auto=1`, waits for the bench and the
// training to finish, and checks that the page reports the adapter and every row; keeps a
// screenshot (argument 1, default target/web-page.png) and the page's JSON beside it.
//
//   node web/tests/page.mjs [SCREENSHOT.png] [QUERY]
import fs from 'node:fs';
import path from 'node:path';
import { serve, launch, openAndWait, checks, repo } from './browser.mjs';

const shot = path.resolve(process.argv[2] ?? path.join(repo, 'target', 'web-page.png'));
const query = process.argv[3] ?? 'auto=1&reps=1&steps=40&kernels=auto';
// The rows the page runs: the official pair-t head's six dense layers, three passes each.
const layers = ['embed_feature (naive)', 'block1.1', 'block1.3', 'block2.1', 'block2.3', 'decode.1'];
const passes = ['forward', 'dX', 'dW'];
// And the quick bench's memory-bound rows of the pair-t step.
const memory = ['pair_gather pair-t', 'pair_scatter pair-t', 'pair_gather_add pair-t', 'pair_scatter_split pair-t',
  'leaky_relu pair-t', 'leaky_relu backward pair-t', 'adamw (all parameters)'];

const { check, finish } = checks();
const server = await serve();
const browser = await launch();
try {
  const page = await openAndWait(browser, `${server.url}/web/index.html?${query}`, 25 * 60 * 1000);
  fs.mkdirSync(path.dirname(shot), { recursive: true });
  await page.screenshot({ path: shot, fullPage: true });
  console.log(`screenshot: ${shot}`);
  const state = await page.evaluate(() => document.body.dataset.state);
  const error = await page.evaluate(() => document.getElementById('error').textContent);
  check(state === 'done', `the page finished (state ${state}${error ? `: ${error}` : ''})`);
  const adapter = await page.evaluate(() => [...document.querySelectorAll('#adapter tr')]
    .map((tr) => [tr.cells[0].textContent, tr.cells[1].textContent]));
  const name = adapter.find(([k]) => k === 'name');
  check(name && name[1].length > 0, `the adapter is named (${name ? name[1] : 'no name row'})`);
  check(adapter.some(([k]) => k === 'max_storage_buffer_binding_size'), 'the adapter\'s limits are shown');
  const json = await page.evaluate(() => document.getElementById('json').textContent);
  let report = null;
  try { report = JSON.parse(json); } catch { /* checked below */ }
  check(report !== null, 'the run is offered as JSON');
  if (report) {
    fs.writeFileSync(shot.replace(/\.png$/, '.json'), json);
    const a = report.adapters[0];
    check(a.meta && a.meta.implementation && a.meta.date, `the JSON carries the run's metadata (${a.meta?.implementation})`);
    check(a.peak_gflops > 0, `the FMA peak was measured (${a.peak_gflops?.toFixed(1)} GFLOP/s)`);
    const rows = await page.evaluate(() => [...document.querySelectorAll('#rows tbody tr')].map((tr) => tr.cells[0].textContent));
    for (const l of layers) {
      for (const p of passes) {
        const want = `${l} pair-t ${p}`;
        const k = a.kernels.find((r) => r.name === want);
        check(k && k.ms > 0 && rows.includes(want), `row ${want}${k ? `: ${k.ms.toFixed(1)} ms, ${k.pct_of_peak.toFixed(1)} % of peak` : ''}`);
      }
    }
    for (const want of memory) {
      const k = a.kernels.find((r) => r.name === want);
      check(k && k.ms > 0 && k.gbps > 0 && rows.includes(want), `row ${want}${k ? `: ${k.ms.toFixed(1)} ms, ${k.pct_of_peak.toFixed(1)} % of the copy peak` : ''}`);
    }
    const s = a.steps.find((r) => r.repr === 'pair-t' && r.B === 22 && r.n === 8);
    check(s && s.ms > 0 && rows.some((r) => r.startsWith('official pair-t step')),
      `the official pair-t step (B 22, n 8)${s ? `: ${s.ms.toFixed(0)} ms` : ''}`);
  }
  const losses = JSON.parse(await page.evaluate(() => document.body.dataset.losses ?? '[]'));
  check(losses.length > 0 && losses.every(Number.isFinite), `training reported ${losses.length} finite losses`);
  check(losses.length > 10 && losses.at(-1) < losses[0], `the loss fell (${losses[0]?.toFixed(3)} → ${losses.at(-1)?.toFixed(3)})`);
} finally {
  await browser.close();
  await server.close();
  finish();
}
