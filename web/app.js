// The page: opens the engine on this browser's WebGPU, shows the adapter, runs the bench's
// rows and a small training run, and offers the bench run as JSON in `tgraph bench --json`'s
// schema. `?auto=1` runs the bench and the training at once (the browser test does);
// `?kernels=`, `?reps=` and `?steps=` preset the controls.
import init, { Session } from './pkg/tgraph_web.js';

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);
let session = null;
let busy = false;

function setState(state, text) {
  document.body.dataset.state = state;
  $('status').textContent = text ?? '';
}

function fail(e) {
  const msg = e instanceof Error ? e.message : String(e);
  $('error').hidden = false;
  $('error').textContent = msg;
  setState('error', 'failed');
}

function fmt(v, digits = 1) {
  return v === null || v === undefined || Number.isNaN(v) ? '—' : v.toFixed(digits);
}

// What the browser itself says of its adapter (wgpu's WebGPU backend keeps only the
// description, which some browsers leave empty).
async function browserAdapterInfo() {
  const adapter = await navigator.gpu.requestAdapter();
  const i = adapter?.info ?? {};
  return { vendor: i.vendor ?? '', architecture: i.architecture ?? '', device: i.device ?? '', description: i.description ?? '' };
}

async function showAdapter(info) {
  const a = info.adapter;
  const b = await browserAdapterInfo();
  const name = a.name || [b.vendor, b.architecture, b.device, b.description].filter(Boolean).join(' ') || 'unnamed adapter';
  const rows = [
    ['name', name],
    ['vendor / architecture', [b.vendor, b.architecture].filter(Boolean).join(' / ') || '—'], ['backend', a.backend], ['device type', a.device_type],
    ['subgroups', a.subgroup_max_size ? `${a.subgroup_min_size}–${a.subgroup_max_size}` : 'no'],
    ['dense-layer path', info.kernel_path],
    ...Object.entries(info.limits).map(([k, v]) => [k, v.toLocaleString('en')]),
    ['browser', navigator.userAgent],
  ];
  const body = $('adapter').tBodies[0];
  body.replaceChildren(...rows.map(([k, v]) => {
    const tr = document.createElement('tr');
    tr.innerHTML = '<th></th><td></td>';
    tr.cells[0].textContent = k;
    tr.cells[1].textContent = v;
    return tr;
  }));
}

function showRows(report) {
  const a = report.adapters[0];
  const body = $('rows').tBodies[0];
  const line = (cells, cls) => {
    const tr = document.createElement('tr');
    if (cls) tr.className = cls;
    for (const [i, c] of cells.entries()) {
      const td = document.createElement('td');
      td.textContent = c;
      if (i >= 2) td.className = 'num';
      tr.appendChild(td);
    }
    return tr;
  };
  const peaks = [
    line(['FMA peak', '', '', fmt(a.peak_gflops), '100.0']),
    line([`copy peak (${fmt(a.peak_gbps)} GB/s)`, '', '', '', '']),
  ];
  const kernels = a.kernels.map((k) => line([k.name, k.shape, fmt(k.ms, 2),
    k.gflops != null ? fmt(k.gflops) : `${fmt(k.gbps, 2)} GB/s`, fmt(k.pct_of_peak)]));
  const steps = a.steps.map((s) => line([
    `official ${s.repr} step (B ${s.B}, n ${s.n}, ${s.factorized ? 'factorised' : 'naive'}, ${s.fused ? 'fused' : 'unfused'})`,
    `${fmt(s.gflop, 2)} GFLOP`, fmt(s.ms, 1), fmt(s.gflop / (s.ms * 1e-3)), fmt(100 * s.efficiency),
  ], 'step'));
  body.replaceChildren(...peaks, ...kernels, ...steps);
  drawBars(a);
}

// One horizontal bar per row: its share of the adapter's own FMA peak.
function drawBars(a) {
  const rows = [
    ...a.kernels.map((k) => [k.name, k.pct_of_peak]),
    ...a.steps.map((s) => [`official ${s.repr} step`, 100 * s.efficiency]),
  ];
  const c = $('chart');
  const rowH = 20;
  c.height = 40 + rows.length * rowH;
  const g = c.getContext('2d');
  g.clearRect(0, 0, c.width, c.height);
  g.font = '12px system-ui, sans-serif';
  const left = 300, right = c.width - 60;
  const max = Math.max(10, ...rows.map(([, p]) => p));
  g.fillStyle = '#1d232a';
  g.fillText(`% of this adapter's own peak: FMA (${fmt(a.peak_gflops)} GFLOP/s) for compute rows, copy (${fmt(a.peak_gbps, 2)} GB/s) for memory rows`, 6, 16);
  rows.forEach(([name, p], i) => {
    const y = 28 + i * rowH;
    g.fillStyle = '#1d232a';
    g.fillText(name.length > 44 ? name.slice(0, 43) + '…' : name, 6, y + 13);
    g.fillStyle = name.startsWith('official') ? '#c2571a' : '#2f6db5';
    g.fillRect(left, y + 3, Math.max(1, (right - left) * p / max), rowH - 6);
    g.fillStyle = '#1d232a';
    g.fillText(`${fmt(p)} %`, left + (right - left) * p / max + 4, y + 13);
  });
}

function drawLoss(losses) {
  const c = $('loss');
  const g = c.getContext('2d');
  g.clearRect(0, 0, c.width, c.height);
  g.font = '12px system-ui, sans-serif';
  const pad = 40, w = c.width - 2 * pad, h = c.height - 2 * pad;
  const max = Math.max(...losses, 1e-6);
  g.strokeStyle = '#8a939c';
  g.strokeRect(pad, pad, w, h);
  g.fillStyle = '#1d232a';
  g.fillText(`T-Graph L1 loss per step (max ${fmt(max, 3)}, last ${fmt(losses.at(-1), 3)})`, pad, pad - 10);
  g.strokeStyle = '#2f6db5';
  g.lineWidth = 2;
  g.beginPath();
  losses.forEach((l, i) => {
    const x = pad + w * i / Math.max(1, losses.length - 1);
    const y = pad + h * (1 - l / max);
    if (i === 0) g.moveTo(x, y); else g.lineTo(x, y);
  });
  g.stroke();
}

async function open() {
  const kernels = $('kernels').value;
  if (session && session.kernels === kernels) return session.s;
  setState('opening', 'opening the adapter…');
  const s = await Session.open(kernels);
  session = { kernels, s };
  await showAdapter(JSON.parse(s.adapter_json()));
  return s;
}

async function runBench() {
  const s = await open();
  const reps = Math.max(1, Number($('reps').value) || 3);
  const json = await s.bench(reps, `Dawn or the browser's WebGPU (${navigator.userAgent})`,
    new Date().toISOString().replace(/\.\d+Z$/, 'Z'), (what) => setState('bench', `bench: ${what}…`));
  const report = JSON.parse(json);
  showRows(report);
  $('json').textContent = JSON.stringify(report, null, 2);
  const link = $('download');
  link.href = URL.createObjectURL(new Blob([$('json').textContent], { type: 'application/json' }));
  link.hidden = false;
  return report;
}

async function runTraining() {
  const s = await open();
  const steps = Math.max(2, Number(params.get('steps')) || 200);
  const losses = [];
  await s.train(steps, (step, loss) => {
    losses.push(loss);
    setState('training', `training: step ${step + 1} of ${steps}, loss ${fmt(loss, 4)}`);
    if (step % 5 === 0 || step + 1 === steps) drawLoss(losses);
  });
  drawLoss(losses);
  document.body.dataset.losses = JSON.stringify(losses);
  return losses;
}

function guarded(task) {
  return async () => {
    if (busy) return;
    busy = true;
    $('error').hidden = true;
    try {
      await task();
      setState('done', 'done');
    } catch (e) {
      fail(e);
    } finally {
      busy = false;
    }
  };
}

async function main() {
  for (const [key, id] of [['kernels', 'kernels'], ['reps', 'reps']]) {
    if (params.has(key)) $(id).value = params.get(key);
  }
  if (!navigator.gpu) {
    fail('This browser offers no WebGPU (navigator.gpu is missing). Chrome or Edge 113+, or Firefox and Safari with WebGPU enabled, run this page.');
    return;
  }
  await init();
  await open();
  setState('ready', 'ready');
  $('run').onclick = guarded(runBench);
  $('train').onclick = guarded(runTraining);
  if (params.get('auto') === '1') {
    await guarded(async () => { await runBench(); await runTraining(); })();
  }
}

main().catch(fail);
