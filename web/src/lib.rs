//! tgraph in a browser: the engine on the page's WebGPU (`navigator.gpu`) through wgpu's
//! WebGPU backend, exported to JavaScript by wasm-bindgen. `index.html` uses it to show the
//! adapter, run the bench's rows and train a small head; the browser tests use it to run the
//! PyTorch fixture checks. Everything that waits on the GPU returns a promise.
use wasm_bindgen::prelude::*;

pub mod bench;
pub mod clock;
pub mod train;

use tgraph::gpu::{AdapterChoice, Kernels};
use tgraph::{Engine, EngineOptions};

/// A `tgraph::Error` as a JavaScript `Error` with the engine's message.
fn js_error(e: tgraph::Error) -> JsError {
    JsError::new(&e.to_string())
}

/// An engine on the page's adapter.
#[wasm_bindgen]
pub struct Session {
    engine: Engine,
}

#[wasm_bindgen]
impl Session {
    /// Opens the page's adapter. `kernels`: `auto` (the adapter's natural path), `portable`
    /// or `cpu` (the CPU-tuned kernels, for a CPU implementation such as lavapipe).
    pub async fn open(kernels: String) -> Result<Session, JsError> {
        let kernels: Kernels = kernels.parse().map_err(js_error)?;
        let opts = EngineOptions { adapter: AdapterChoice::Index(0), kernels, ..Default::default() };
        let engine = Engine::with_options_async(opts).await.map_err(js_error)?;
        Ok(Session { engine })
    }

    /// The adapter and the limits the engine runs with, as JSON.
    pub fn adapter_json(&self) -> String {
        let l = self.engine.limits();
        serde_json::json!({
            "adapter": self.engine.adapter(),
            "kernel_path": self.engine.linear_path().as_str(),
            "limits": {
                "max_storage_buffer_binding_size": l.max_storage_buffer_binding_size,
                "max_buffer_size": l.max_buffer_size,
                "max_storage_buffers_per_shader_stage": l.max_storage_buffers_per_shader_stage,
                "max_compute_workgroup_storage_size": l.max_compute_workgroup_storage_size,
                "max_compute_invocations_per_workgroup": l.max_compute_invocations_per_workgroup,
                "max_compute_workgroup_size_x": l.max_compute_workgroup_size_x,
                "max_compute_workgroups_per_dimension": l.max_compute_workgroups_per_dimension,
            },
        })
        .to_string()
    }

    /// Runs the bench's rows (`reps` timed runs each) and resolves to a JSON report in
    /// `tgraph bench --json`'s schema. `implementation` and `date` describe the run (the
    /// page passes the browser and the time); `progress(what)` is called before each row.
    pub fn bench(
        &self,
        reps: usize,
        implementation: String,
        date: String,
        progress: js_sys::Function,
    ) -> js_sys::Promise {
        let engine = self.engine.clone();
        wasm_bindgen_futures::future_to_promise(async move {
            let say = |what: &str| {
                let _ = progress.call1(&JsValue::NULL, &JsValue::from_str(what));
            };
            let m = bench::run(&engine, reps, &say).await.map_err(|e| JsValue::from(js_error(e)))?;
            Ok(JsValue::from_str(&report(&engine, m, implementation, date)))
        })
    }

    /// Trains a small head for `steps` steps; `on_step(step, loss)` after each. Resolves to
    /// the losses.
    pub fn train(&self, steps: usize, on_step: js_sys::Function) -> js_sys::Promise {
        let engine = self.engine.clone();
        wasm_bindgen_futures::future_to_promise(async move {
            let tell = |step: usize, loss: f32| {
                let _ = on_step.call2(&JsValue::NULL, &JsValue::from(step as u32), &JsValue::from(loss));
            };
            let losses = train::run(&engine, steps, &tell).await.map_err(|e| JsValue::from(js_error(e)))?;
            Ok(JsValue::from_str(&serde_json::to_string(&losses).unwrap_or_default()))
        })
    }
}

#[wasm_bindgen]
impl Session {
    /// The per-op PyTorch fixtures (`tests/fixtures/NAME.op.safetensors`).
    pub fn op_fixture_names() -> Vec<String> {
        tgraph_conformance::OP_FIXTURES.iter().map(|s| s.to_string()).collect()
    }

    /// The whole-head parity fixtures (`tests/fixtures/NAME.in.safetensors` and
    /// `NAME.expected.safetensors`).
    pub fn parity_fixture_names() -> Vec<String> {
        tgraph_conformance::PARITY_FIXTURES.iter().map(|s| s.to_string()).collect()
    }

    /// Runs the per-op fixture `name` (the file's bytes) on this session's engine, as the
    /// native suite does; resolves to its deviations as JSON.
    pub fn op_fixture(&self, name: String, bytes: Vec<u8>) -> js_sys::Promise {
        let engine = self.engine.clone();
        wasm_bindgen_futures::future_to_promise(async move {
            let devs = tgraph_conformance::op_fixture(&engine, &name, &bytes)
                .await
                .map_err(|e| JsValue::from(js_error(e)))?;
            Ok(JsValue::from_str(&deviations_json(&devs)))
        })
    }

    /// Replays the parity fixture `name` (its input and expected files' bytes) with the
    /// factorised or the naive first layer; resolves to its deviations as JSON.
    pub fn parity_fixture(
        &self,
        name: String,
        input: Vec<u8>,
        expected: Vec<u8>,
        factorized: bool,
    ) -> js_sys::Promise {
        let engine = self.engine.clone();
        wasm_bindgen_futures::future_to_promise(async move {
            let devs = tgraph_conformance::parity_fixture(&engine, &name, &input, &expected, factorized)
                .await
                .map_err(|e| JsValue::from(js_error(e)))?;
            Ok(JsValue::from_str(&deviations_json(&devs)))
        })
    }
}

/// Deviations as `[{fixture, tensor, kernels, err, tol, ok, text}]` (a non-finite `err` is null).
fn deviations_json(devs: &[tgraph_conformance::Deviation]) -> String {
    let rows: Vec<serde_json::Value> = devs
        .iter()
        .map(|d| {
            serde_json::json!({
                "fixture": d.fixture, "tensor": d.tensor, "kernels": d.kernels,
                "err": d.err.is_finite().then_some(d.err), "tol": d.tol, "ok": d.ok(), "text": d.to_string(),
            })
        })
        .collect();
    serde_json::Value::Array(rows).to_string()
}

/// The commit the module was built from (scripts/build-web.sh passes `TGRAPH_COMMIT`).
fn build_commit() -> &'static str {
    option_env!("TGRAPH_COMMIT").unwrap_or("unknown")
}

/// `tgraph bench --json`'s schema: one adapter, its run's metadata, its peaks and rows.
fn report(engine: &Engine, m: bench::Measured, implementation: String, date: String) -> String {
    let a = engine.adapter();
    let driver = format!("{} {}", a.driver, a.driver_info).trim().to_string();
    let probe_failures: Vec<&str> =
        m.kernels.iter().filter(|k| k.probe_failure).map(|k| k.name.as_str()).collect();
    serde_json::json!({
        "adapters": [{
            "meta": {
                "commit": build_commit(),
                "date": date,
                "implementation": implementation,
                "driver": driver,
                "adapter": a.name,
                "backend": a.backend,
                "kernel_path": engine.linear_path().as_str(),
                "torch": null,
            },
            "name": a.name,
            "backend": a.backend,
            "device_type": a.device_type,
            "driver": driver,
            "timing": "wall",
            "peak_gflops": m.peak_gflops,
            "peak_gflops_median": m.peak_gflops,
            "peak_gbps": m.peak_gbps,
            "peak_probes": [m.peak_gflops],
            "probe_failures": probe_failures,
            "cold_start_ms": 0.0,
            "kernels": m.kernels,
            "steps": m.steps,
            "experiment_steps": [],
            "pytorch_peaks": [],
            "pytorch_steps": [],
        }],
    })
    .to_string()
}
