// Compiles every kernel of the engine with Dawn (Chrome's WebGPU implementation, whose WGSL
// compiler is Tint), through the npm `webgpu` package's dawn.node:
//
//   node web/tests/dawn-compile.mjs KERNELS.json
//
// KERNELS.json is written by tests/dawn.rs (`cargo test --test dawn -- --ignored`):
// { "families": [ { name, features, webgpu_source, prepended_lines, layout, overrides,
//   entries: [ { entry, constants, needs, bindings } ] } ] }.
//
// For each family: createShaderModule on its WebGPU source and getCompilationInfo (every
// warning and error, with its line:col in that source). For each entry point, two pipelines,
// with createComputePipelineAsync and the entry's override constants:
//   [auto]    layout 'auto'; then a bind group with exactly the bindings naga says the entry
//             uses, typed from the family's layout, against the pipeline's derived group 0
//             (fails where Dawn sees another set of bindings or another buffer type);
//   [layout]  the family's own bind group layout, as the engine creates it (uniform at 0,
//             read-only and read-write storage as declared): fails where an access mode or a
//             type differs from the shader's.
// A family whose features the adapter lacks is not compiled, and each of its kernels counts
// as failed. Output: one line per kernel, `ok family::entry` or
// `FAIL family::entry [variant] line:col message`, Tint's warnings as `warn family line:col
// message` (its infos as `note ...`), then
// `N passed, M failed` alone on a line. Exit code 1 on any failure.
import { readFileSync } from 'node:fs';
import { create, globals } from 'webgpu';

Object.assign(globalThis, globals);

const path = process.argv[2];
if (!path) {
  console.error('usage: node web/tests/dawn-compile.mjs KERNELS.json');
  process.exit(2);
}
const { families } = JSON.parse(readFileSync(path, 'utf8'));

const gpu = create([]);
const adapter = await gpu.requestAdapter();
if (!adapter) {
  console.error(
    'FAIL no adapter: Dawn found no usable device. On the CPU it needs a Mesa >= 24 lavapipe ' +
      '(Debian 12\'s Mesa 22.3 is refused): scripts/install-mesa25.sh DIR, then . DIR/env.sh',
  );
  console.log('0 passed, 1 failed');
  process.exit(1);
}
const info = adapter.info;
const offered = (f) => adapter.features.has(f);
console.log(
  `adapter: vendor=${JSON.stringify(info.vendor)} architecture=${JSON.stringify(info.architecture)} ` +
    `device=${JSON.stringify(info.device)} description=${JSON.stringify(info.description)}` +
    (info.subgroupMinSize ? ` subgroup sizes ${info.subgroupMinSize}..${info.subgroupMaxSize}` : ''),
);
console.log(`adapter offers: subgroups=${offered('subgroups')} shader-f16=${offered('shader-f16')}`);
if (gpu.wgslLanguageFeatures) {
  console.log(`WGSL language features: ${[...gpu.wgslLanguageFeatures].sort().join(' ') || '(none)'}`);
}

// Every feature some family needs and the adapter offers; WebGPU's default limits otherwise,
// as the engine's device has.
const wanted = [...new Set(families.flatMap((f) => f.features))];
const requiredFeatures = wanted.filter(offered);
const device = await adapter.requestDevice({ requiredFeatures });
console.log(`device features requested: ${requiredFeatures.join(' ') || '(none)'}`);
const uncaptured = [];
device.addEventListener('uncapturederror', (e) => uncaptured.push(e.error.message));

const bufferType = { uniform: 'uniform', read: 'read-only-storage', read_write: 'storage' };
// One buffer per binding type, large enough for any minBindingSize Dawn derives.
const buffers = {
  uniform: device.createBuffer({ size: 65536, usage: GPUBufferUsage.UNIFORM }),
  storage: device.createBuffer({ size: 1 << 20, usage: GPUBufferUsage.STORAGE }),
};
const bufferFor = (bind) => (bind === 'uniform' ? buffers.uniform : buffers.storage);

let passed = 0;
let failed = 0;
let warnings = 0;
const oneLine = (s) => String(s).trim().replace(/\s*\n\s*/g, ' | ');

// Runs `f` in validation and internal error scopes; the errors it raised, as messages.
async function scoped(f) {
  device.pushErrorScope('validation');
  device.pushErrorScope('internal');
  let thrown = null;
  let value;
  try {
    value = await f();
  } catch (e) {
    thrown = e;
  }
  const errors = [await device.popErrorScope(), await device.popErrorScope()]
    .filter(Boolean)
    .map((e) => e.message);
  if (thrown) errors.unshift(thrown.message ?? String(thrown));
  return { value, errors };
}

for (const fam of families) {
  const kernels = fam.entries.map((e) => `${fam.name}::${e.entry}`);
  const missing = fam.features.filter((f) => !offered(f));
  if (missing.length) {
    for (const k of kernels) {
      console.log(`FAIL ${k} [module] not compiled: the adapter does not offer ${missing.join(', ')}`);
      failed++;
    }
    continue;
  }
  if (fam.overrides.length) {
    const o = fam.overrides.map((o) => `${o.name}${o.id === null ? '' : `@${o.id}`}${o.has_default ? '' : ' (no default)'}`);
    console.log(`overrides ${fam.name}: ${o.join(', ')}`);
  }

  // The module, and what Tint says about it.
  const lines = fam.webgpu_source.split('\n');
  const where = (m) => {
    const text = lines[m.lineNum - 1];
    const shifted = fam.prepended_lines && m.lineNum > fam.prepended_lines;
    const src = shifted ? ` (source line ${m.lineNum - fam.prepended_lines})` : '';
    return `${m.lineNum}:${m.linePos}${src} ${oneLine(m.message)}${text === undefined ? '' : ` | ${text.trim()}`}`;
  };
  const made = await scoped(async () => {
    const module = device.createShaderModule({ label: fam.name, code: fam.webgpu_source });
    return { module, info: await module.getCompilationInfo() };
  });
  const messages = made.value?.info.messages ?? [];
  // Warnings count; Tint's infos are notes on a warning or an error (where a non-uniform
  // value comes from).
  for (const m of messages.filter((m) => m.type !== 'error')) {
    console.log(`${m.type === 'warning' ? 'warn' : 'note'} ${fam.name} ${where(m)}`);
    if (m.type === 'warning') warnings++;
  }
  // Tint's errors with their positions; else whatever the scopes caught.
  let moduleErrors = messages.filter((m) => m.type === 'error').map(where);
  if (!moduleErrors.length) moduleErrors = made.errors.map((e) => `0:0 ${oneLine(e)}`);
  if (moduleErrors.length) {
    for (const k of kernels) {
      for (const e of moduleErrors) console.log(`FAIL ${k} [module] ${e}`);
      failed++;
    }
    continue;
  }
  const module = made.value.module;

  // The family's bind group layout as the engine builds it.
  const entriesOf = (bindings) =>
    bindings.map((b) => ({
      binding: b,
      visibility: GPUShaderStage.COMPUTE,
      buffer: { type: bufferType[fam.layout[b]] },
    }));
  const familyLayout = await scoped(() => {
    const bgl = device.createBindGroupLayout({ label: fam.name, entries: entriesOf(fam.layout.map((_, b) => b)) });
    return device.createPipelineLayout({ label: fam.name, bindGroupLayouts: [bgl] });
  });

  for (const e of fam.entries) {
    const kernel = `${fam.name}::${e.entry}`;
    const compute = { module, entryPoint: e.entry, constants: e.constants };
    const fails = [];
    const fail = (variant, errors) => {
      for (const err of errors) fails.push(`[${variant}] ${/^\d+:\d+ /.test(err) ? err : `0:0 ${oneLine(err)}`}`);
    };

    const auto = await scoped(() => device.createComputePipelineAsync({ label: kernel, layout: 'auto', compute }));
    fail('auto', auto.errors);
    if (auto.value) {
      const bound = await scoped(() => {
        const layout = auto.value.getBindGroupLayout(0);
        device.createBindGroup({
          label: kernel,
          layout,
          entries: e.bindings.map((b) => ({ binding: b, resource: { buffer: bufferFor(fam.layout[b]) } })),
        });
      });
      fail(`auto: bindings ${JSON.stringify(e.bindings)}`, bound.errors);
    }

    if (familyLayout.errors.length) {
      fail('layout', familyLayout.errors);
    } else {
      const explicit = await scoped(() =>
        device.createComputePipelineAsync({ label: kernel, layout: familyLayout.value, compute }),
      );
      fail('layout', explicit.errors);
    }

    if (fails.length) {
      for (const f of fails) console.log(`FAIL ${kernel} ${f}`);
      failed++;
    } else {
      console.log(`ok ${kernel}`);
      passed++;
    }
  }
}

for (const m of uncaptured) {
  console.log(`FAIL uncaptured error: ${oneLine(m)}`);
  failed++;
}
console.log(`${warnings} warnings`);
console.log(`${passed} passed, ${failed} failed`);
device.destroy();
process.exit(failed ? 1 : 0);
