// The PyTorch fixtures in the browser: every per-op fixture and every whole-head parity
// fixture (factorised and naive first layer) of tests/fixtures, run by the page's wasm build
// (crate tgraph-conformance, the code the native suite runs) on Chromium's WebGPU (Dawn), once
// with the CPU-tuned kernels and once with the portable ones, within the native tolerances.
// A failure names the fixture, the tensor and the kernels that produced it.
//
//   node web/tests/conformance.mjs [cpu,portable]
import { serve, launch, checks } from './browser.mjs';

const paths = (process.argv[2] ?? 'cpu,portable').split(',');
const { check, finish } = checks();
const server = await serve();
const browser = await launch();
try {
  const page = await browser.newPage();
  page.on('pageerror', (e) => console.log(`  page error: ${e.message}`));
  await page.goto(`${server.url}/web/tests/conformance.html`);
  for (const kernels of paths) {
    const results = await page.evaluate(async (kernels) => {
      const mod = await import('/web/pkg/tgraph_web.js');
      await mod.default();
      const s = await mod.Session.open(kernels);
      const path = JSON.parse(s.adapter_json()).kernel_path;
      const bytes = async (f) => new Uint8Array(await (await fetch(`/tests/fixtures/${f}`)).arrayBuffer());
      const out = [];
      const run = async (what, promise) => {
        try {
          out.push({ what, path, devs: JSON.parse(await promise) });
        } catch (e) {
          out.push({ what, path, error: String(e && e.message ? e.message : e) });
        }
      };
      for (const name of mod.Session.op_fixture_names()) {
        await run(name, s.op_fixture(name, await bytes(`${name}.op.safetensors`)));
      }
      for (const name of mod.Session.parity_fixture_names()) {
        const [i, e] = [await bytes(`${name}.in.safetensors`), await bytes(`${name}.expected.safetensors`)];
        for (const factorized of [true, false]) {
          await run(`${name} (${factorized ? 'factorised' : 'naive'})`, s.parity_fixture(name, i, e, factorized));
        }
      }
      return out;
    }, kernels);
    for (const r of results) {
      if (r.error) {
        check(false, `[${kernels} → ${r.path}] ${r.what}: ${r.error}`);
        continue;
      }
      const bad = r.devs.filter((d) => !d.ok);
      const worst = r.devs.reduce((m, d) => Math.max(m, d.err === 0 ? 0 : (d.err ?? Infinity) / d.tol), 0);
      check(r.devs.length > 0 && bad.length === 0,
        `[${kernels} → ${r.path}] ${r.what}: ${r.devs.length} tensors, worst ${(100 * worst).toFixed(1)} % of tolerance`);
      for (const d of bad) console.log(`    ${d.text}`);
    }
  }
} finally {
  await browser.close();
  await server.close();
  finish();
}
