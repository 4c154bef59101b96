//! `tgraph._tgraph`: the native half of the Python package. Thin wrappers over the engine:
//! numpy arrays in and out, engine errors raised with the engine's message as
//! `tgraph.TGraphError` (a `ValueError`: bad input) or `tgraph.TGraphDeviceError` (a
//! `RuntimeError`: the GPU failed), and the GIL released whenever the GPU (or the CPU
//! geometry) works.
//!
//! The Python half (`tgraph/__init__.py`, `tgraph/torch.py`) checks dtypes, converts torch
//! tensors and builds the `nn.Module`; everything that can be validated by the engine is
//! left to the engine, so both languages see the same messages.
use glam::DVec3;
use numpy::{PyArray1, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::Mutex;
use tgraph::geometry::metrics::{aggregate_by_n, batch_metrics, Thresholds};
use tgraph::geometry::pose::{mat3_from_rows, mat3_to_rows};
use tgraph::geometry::targets::TargetOptions;
use tgraph::geometry::Pose;
use tgraph::gpu::AdapterChoice;
use tgraph::gpu::{shared_engine_with, EngineOptions};
use tgraph::{AdamWConfig, BatchLayout, FeatureGrad, Features, HeadConfig, StepOptions};

pyo3::create_exception!(
    _tgraph,
    TGraphError,
    PyValueError,
    "Bad input reported by the tgraph engine (shapes, values, settings, files, an unknown adapter)."
);

pyo3::create_exception!(
    _tgraph,
    TGraphDeviceError,
    PyRuntimeError,
    "A GPU failure reported by the tgraph engine (no adapter, a lost device, out of memory, wgpu \
     validation, a kernel the device cannot run, non-finite values produced by a step)."
);

/// The engine's error as a Python exception: bad input a `TGraphError` (`ValueError`), a
/// failure of the GPU or of the step a `TGraphDeviceError` (`RuntimeError`).
fn err(e: tgraph::Error) -> PyErr {
    use tgraph::Error as E;
    match e {
        E::AdapterNotFound { .. }
        | E::InvalidInput(_)
        | E::Shape { .. }
        | E::NonFinite { .. }
        | E::Io { .. }
        | E::Safetensors { .. }
        | E::Checkpoint(_)
        | E::Parse { .. }
        | E::Metadata { .. }
        | E::Geometry(_)
        | E::NotOrthonormal { .. }
        | E::CoincidentCameras { .. } => TGraphError::new_err(e.to_string()),
        E::NoAdapter { .. }
        | E::RequestDevice { .. }
        | E::Validation { .. }
        | E::OutOfMemory { .. }
        | E::DeviceLost { .. }
        | E::Readback(_)
        | E::KernelLimit { .. }
        | E::TooLarge { .. }
        | E::Shader { .. }
        | E::Poisoned(_)
        | E::Layout { .. }
        | E::Anomaly { .. } => TGraphDeviceError::new_err(e.to_string()),
    }
}

fn shape_err(what: &str, expected: String, got: &[usize]) -> PyErr {
    err(tgraph::Error::shape(what, expected, format!("{got:?}")))
}

/// The tensor of parameter `s` in a map of host tensors by name.
fn named(
    values: &std::collections::HashMap<String, Vec<f32>>,
    s: &tgraph::ParamSpec,
) -> tgraph::Result<Vec<f32>> {
    values
        .get(&s.name)
        .cloned()
        .ok_or_else(|| tgraph::Error::Checkpoint(format!("no parameter named {:?}", s.name)))
}

/// A contiguous copy of an array's data (the copy lets the GIL go while the engine reads it).
fn host<T: numpy::Element + Copy>(what: &str, a: &PyReadonlyArrayDyn<'_, T>) -> PyResult<Vec<T>> {
    match a.as_slice() {
        Ok(s) => Ok(s.to_vec()),
        Err(_) => Err(PyTypeError::new_err(format!("{what} must be a C-contiguous array"))),
    }
}

fn poses_from(
    r: &PyReadonlyArrayDyn<'_, f64>,
    t: &PyReadonlyArrayDyn<'_, f64>,
    side: &str,
) -> PyResult<Vec<Pose>> {
    let (rs, ts) = (r.shape(), t.shape());
    if rs.len() != 3 || rs[1..] != [3, 3] {
        return Err(shape_err(&format!("{side}R"), "[N, 3, 3]".into(), rs));
    }
    let n = rs[0];
    if ts != [n, 3] {
        return Err(shape_err(&format!("{side}t"), format!("[{n}, 3]"), ts));
    }
    let (r, t) = (host("R", r)?, host("t", t)?);
    Ok((0..n)
        .map(|k| {
            let m = &r[9 * k..9 * k + 9];
            let rot = mat3_from_rows([[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]]);
            Pose::new(rot, DVec3::new(t[3 * k], t[3 * k + 1], t[3 * k + 2]))
        })
        .collect())
}

fn layout_of(offsets: &[i64], num_cameras: usize) -> PyResult<BatchLayout> {
    BatchLayout::from_i64(offsets, num_cameras).map_err(err)
}

/// The layout the offsets describe (N = their last entry); the engine then checks the
/// features against it, naming the expected `[N, D]`.
fn layout_from(offsets: &[i64]) -> PyResult<BatchLayout> {
    let n = offsets.last().copied().unwrap_or(0).max(0) as usize;
    layout_of(offsets, n)
}

/// `(targets [R, 3] f32, mask [R] f32)` of a batch of world-to-camera poses.
/// An f32 array handed to Python.
type F32Array<'py> = Bound<'py, PyArrayDyn<f32>>;

#[pyfunction]
#[pyo3(signature = (r, t, offsets, repr = "pair-t", theta_min_deg = 1.0))]
fn build_targets<'py>(
    py: Python<'py>,
    r: PyReadonlyArrayDyn<'py, f64>,
    t: PyReadonlyArrayDyn<'py, f64>,
    offsets: Vec<i64>,
    repr: &str,
    theta_min_deg: f64,
) -> PyResult<(F32Array<'py>, F32Array<'py>)> {
    let poses = poses_from(&r, &t, "")?;
    let repr: tgraph::Repr = repr.parse().map_err(err)?;
    let out = py.detach(|| {
        let layout = BatchLayout::from_i64(&offsets, poses.len())?;
        tgraph::geometry::targets::build_targets(&poses, &layout, repr, &TargetOptions { theta_min_deg })
    });
    let out = out.map_err(err)?;
    let rows = out.num_rows();
    let targets = PyArray1::from_vec(py, out.targets).reshape(vec![rows, 3])?;
    let mask = PyArray1::from_vec(py, out.mask).reshape(vec![rows])?;
    Ok((targets, mask))
}

/// The output of `tgraph metrics --json` (a JSON object keyed by n), as text.
#[pyfunction]
#[pyo3(signature = (pred_r, pred_t, gt_r, gt_t, offsets, rotation_deg = 15.0, center = 0.2, translation = 0.2))]
#[allow(clippy::too_many_arguments)]
fn metrics_json(
    py: Python<'_>,
    pred_r: PyReadonlyArrayDyn<'_, f64>,
    pred_t: PyReadonlyArrayDyn<'_, f64>,
    gt_r: PyReadonlyArrayDyn<'_, f64>,
    gt_t: PyReadonlyArrayDyn<'_, f64>,
    offsets: Vec<i64>,
    rotation_deg: f64,
    center: f64,
    translation: f64,
) -> PyResult<String> {
    let pred = poses_from(&pred_r, &pred_t, "pred_")?;
    let gt = poses_from(&gt_r, &gt_t, "gt_")?;
    let layout = layout_of(&offsets, gt.len())?;
    let th = Thresholds { rotation_deg, center, translation };
    let seqs = py.detach(|| batch_metrics(&pred, &gt, &layout, &th)).map_err(err)?;
    // The same text as the CLI: keys in numeric order.
    let entries = aggregate_by_n(&seqs)
        .iter()
        .map(|(n, m)| Ok(format!("\"{n}\": {}", serde_json::to_string(m)?)))
        .collect::<Result<Vec<_>, serde_json::Error>>()
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(format!("{{{}}}", entries.join(", ")))
}

/// A rig file as a dict: `R` [N, 3, 3] and `t` [N, 3] (float64, world-to-camera), `names`,
/// `kind` and `format`.
#[pyfunction]
fn load_rig<'py>(py: Python<'py>, path: std::path::PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let rig = py.detach(|| tgraph::geometry::rigs::load_rig(&path)).map_err(err)?;
    let n = rig.poses.len();
    let r: Vec<f64> = rig.poses.iter().flat_map(|p| mat3_to_rows(p.r).into_iter().flatten()).collect();
    let t: Vec<f64> = rig.poses.iter().flat_map(|p| p.t.to_array()).collect();
    let d = PyDict::new(py);
    d.set_item("R", PyArray1::from_vec(py, r).reshape(vec![n, 3, 3])?)?;
    d.set_item("t", PyArray1::from_vec(py, t).reshape(vec![n, 3])?)?;
    d.set_item("names", rig.names)?;
    d.set_item("kind", rig.kind.as_str())?;
    d.set_item("format", rig.format.as_str())?;
    Ok(d)
}

/// `tgraph adapters --json`, as text.
#[pyfunction]
fn adapters_json(py: Python<'_>) -> PyResult<String> {
    let list = py.detach(tgraph::gpu::list_adapters);
    serde_json::to_string(&list).map_err(|e| PyValueError::new_err(e.to_string()))
}

fn adapter_choice(adapter: Option<&Bound<'_, PyAny>>) -> PyResult<AdapterChoice> {
    match adapter {
        None => Ok(AdapterChoice::from_env()),
        Some(a) if a.is_none() => Ok(AdapterChoice::from_env()),
        Some(a) => {
            if let Ok(k) = a.extract::<usize>() {
                Ok(AdapterChoice::Index(k))
            } else if let Ok(name) = a.extract::<String>() {
                Ok(AdapterChoice::Named(name))
            } else {
                Err(PyTypeError::new_err(
                    "adapter must be None, an adapter name or an index into tgraph.adapters()",
                ))
            }
        }
    }
}

/// The engine's T-Graph head behind a lock (the lock is what lets the GIL go during a step).
#[pyclass(module = "tgraph._tgraph", name = "Head")]
struct Head {
    inner: Mutex<tgraph::TGraphHead>,
    adapter: String,
}

type Grads<'py> = Vec<Bound<'py, PyArrayDyn<f32>>>;

impl Head {
    fn lock(&self) -> PyResult<std::sync::MutexGuard<'_, tgraph::TGraphHead>> {
        self.inner.lock().map_err(|_| PyValueError::new_err("the head was poisoned by an earlier failure"))
    }

    /// Features `[N, D]` as a host copy, checked against D.
    /// Every parameter's tensor from a dict of float32 arrays under the parameter names, each
    /// of its exact shape.
    fn named_host(
        &self,
        values: &Bound<'_, PyDict>,
    ) -> PyResult<std::collections::HashMap<String, Vec<f32>>> {
        let specs = self.param_specs()?;
        let mut out = std::collections::HashMap::new();
        for (name, shape) in &specs {
            let item = values
                .get_item(name)?
                .ok_or_else(|| err(tgraph::Error::Checkpoint(format!("no parameter named {name:?}"))))?;
            let a: PyReadonlyArrayDyn<'_, f32> = item.extract()?;
            if a.shape() != shape.as_slice() {
                return Err(shape_err(name, format!("{shape:?}"), a.shape()));
            }
            out.insert(name.clone(), host(name, &a)?);
        }
        Ok(out)
    }

    fn features(&self, f: &PyReadonlyArrayDyn<'_, f32>, d: usize) -> PyResult<Vec<f32>> {
        let s = f.shape();
        if s.len() != 2 || s[1] != d {
            return Err(shape_err("features", format!("[N, {d}]"), s));
        }
        host("features", f)
    }
}

#[pymethods]
impl Head {
    #[new]
    #[pyo3(signature = (dim, h1, h2, repr, reduction, negative_slope, adapter = None, seed = 0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        dim: usize,
        h1: usize,
        h2: usize,
        repr: &str,
        reduction: &str,
        negative_slope: f64,
        adapter: Option<&Bound<'_, PyAny>>,
        seed: u64,
    ) -> PyResult<Self> {
        let mut cfg = HeadConfig::new(dim, h1, h2, repr.parse().map_err(err)?);
        cfg.reduction = reduction.parse().map_err(err)?;
        cfg.negative_slope = negative_slope;
        cfg.seed = seed;
        let choice = adapter_choice(adapter)?;
        let head = py
            .detach(|| {
                // TGRAPH_KERNELS, TGRAPH_LINEAR and TGRAPH_KERNEL_TIER (one shared engine per
                // choice of them) and the head's TGRAPH_FUSED, read when the head is made.
                let env = |k: &str| std::env::var(k).ok();
                let opts = EngineOptions { adapter: choice, ..Default::default() }.with_vars(env)?;
                let engine = shared_engine_with(opts)?;
                let options = tgraph::HeadOptions::default().with_vars(env)?;
                tgraph::TGraphHead::with_options(&engine, cfg, options)
            })
            .map_err(err)?;
        let adapter = head.engine().adapter().label();
        Ok(Head { inner: Mutex::new(head), adapter })
    }

    /// The adapter's type: `DiscreteGpu`, `IntegratedGpu`, `VirtualGpu`, `Cpu` or `Other`.
    #[getter]
    fn device_type(&self) -> PyResult<String> {
        Ok(self.lock()?.engine().adapter().device_type.clone())
    }

    /// `name (backend)` of the adapter the head runs on.
    #[getter]
    fn adapter(&self) -> String {
        self.adapter.clone()
    }

    /// `(name, shape)` of every parameter, in module order.
    fn param_specs(&self) -> PyResult<Vec<(String, Vec<usize>)>> {
        Ok(self.lock()?.params().specs().iter().map(|s| (s.name.clone(), s.shape.clone())).collect())
    }

    /// Loss rows of a batch layout.
    fn num_rows(&self, offsets: Vec<i64>) -> PyResult<usize> {
        let layout = layout_from(&offsets)?;
        Ok(self.lock()?.num_rows(&layout))
    }

    /// Every parameter as a float32 array of its PyTorch shape (one GPU read).
    fn get_params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let values = py.detach(|| self.lock().map(|h| h.params().values()))?.map_err(err)?;
        let d = PyDict::new(py);
        for (name, shape, data) in values {
            d.set_item(name, PyArray1::from_vec(py, data).reshape(shape)?)?;
        }
        Ok(d)
    }

    /// Replaces the parameter values (the AdamW state stays); every name must be present
    /// with its exact shape. Nothing changes on error.
    fn set_params(&self, py: Python<'_>, values: &Bound<'_, PyDict>) -> PyResult<()> {
        let host_values = self.named_host(values)?;
        let get = |s: &tgraph::ParamSpec| named(&host_values, s);
        py.detach(|| self.lock().map(|mut h| h.params_mut().set_values(&get)))?.map_err(err)
    }

    /// The engine optimizer's state: `(steps applied, exp_avg, exp_avg_sq)`, the moments as
    /// dicts of float32 arrays under the parameter names (one GPU read).
    fn optimizer_state<'py>(
        &self,
        py: Python<'py>,
    ) -> PyResult<(u64, Bound<'py, PyDict>, Bound<'py, PyDict>)> {
        let (step, (m, v)) = py
            .detach(|| -> tgraph::Result<_> {
                let h = self.lock().map_err(|e| tgraph::Error::Poisoned(e.to_string()))?;
                Ok((h.params().optimizer_state()?.0, h.params().moments()?))
            })
            .map_err(err)?;
        let dict = |tensors: Vec<tgraph::NamedTensor>| -> PyResult<Bound<'py, PyDict>> {
            let d = PyDict::new(py);
            for (name, shape, data) in tensors {
                d.set_item(name, PyArray1::from_vec(py, data).reshape(shape)?)?;
            }
            Ok(d)
        };
        Ok((step, dict(m)?, dict(v)?))
    }

    /// Restores the engine optimizer's state (as [`Head::optimizer_state`] gives it): the
    /// next step is step `step + 1` with these moments. Nothing changes on error.
    fn set_optimizer_state(
        &self,
        py: Python<'_>,
        step: u64,
        exp_avg: &Bound<'_, PyDict>,
        exp_avg_sq: &Bound<'_, PyDict>,
    ) -> PyResult<()> {
        let (m, v) = (self.named_host(exp_avg)?, self.named_host(exp_avg_sq)?);
        if let Some((name, k)) = v.iter().find_map(|(n, x)| x.iter().position(|e| *e < 0.0).map(|k| (n, k))) {
            return Err(err(tgraph::Error::Checkpoint(format!("exp_avg_sq {name}[{k}] is negative"))));
        }
        py.detach(|| -> tgraph::Result<()> {
            let mut h = self.lock().map_err(|e| tgraph::Error::Poisoned(e.to_string()))?;
            let values: std::collections::HashMap<String, Vec<f32>> =
                h.params().values()?.into_iter().map(|(n, _, d)| (n, d)).collect();
            let (gv, gm, gs) = (
                |s: &tgraph::ParamSpec| named(&values, s),
                |s: &tgraph::ParamSpec| named(&m, s),
                |s: &tgraph::ParamSpec| named(&v, s),
            );
            h.params_mut().load(&gv, Some((&gm, &gs, step)))
        })
        .map_err(err)
    }

    /// Forward, loss and backward on the engine without an update:
    /// `(loss, dL/dfeatures [N, D], [gradient of each parameter, module order])`.
    fn gradients<'py>(
        &self,
        py: Python<'py>,
        features: PyReadonlyArrayDyn<'py, f32>,
        offsets: Vec<i64>,
        targets: PyReadonlyArrayDyn<'py, f32>,
        mask: PyReadonlyArrayDyn<'py, f32>,
    ) -> PyResult<(f32, Bound<'py, PyArrayDyn<f32>>, Grads<'py>)> {
        let d = self.lock()?.config().feature_dim;
        let f = self.features(&features, d)?;
        let (t, m) = (host("targets", &targets)?, host("mask", &mask)?);
        let n = f.len() / d;
        let (loss, df, grads) = py.detach(|| -> PyResult<_> {
            let layout = layout_from(&offsets)?;
            self.lock()?.gradients(&layout, Features::Host(&f), &t, &m).map_err(err)
        })?;
        let df = PyArray1::from_vec(py, df).reshape(vec![n, d])?;
        let grads = grads
            .into_iter()
            .map(|(_, shape, g)| PyArray1::from_vec(py, g).reshape(shape))
            .collect::<PyResult<Vec<_>>>()?;
        Ok((loss, df, grads))
    }

    /// One engine training step (forward, loss, backward, the fused AdamW):
    /// `(loss before the update, dL/dfeatures [N, D] or None)`.
    fn step<'py>(
        &self,
        py: Python<'py>,
        features: PyReadonlyArrayDyn<'py, f32>,
        offsets: Vec<i64>,
        targets: PyReadonlyArrayDyn<'py, f32>,
        mask: PyReadonlyArrayDyn<'py, f32>,
        want_grad: bool,
    ) -> PyResult<(f32, Option<Bound<'py, PyArrayDyn<f32>>>)> {
        let d = self.lock()?.config().feature_dim;
        let f = self.features(&features, d)?;
        let (t, m) = (host("targets", &targets)?, host("mask", &mask)?);
        let n = f.len() / d;
        let opts = StepOptions {
            read_loss: true,
            feature_grad: if want_grad { FeatureGrad::Host } else { FeatureGrad::None },
            // A step whose gradients are not finite is refused on the GPU (nothing changes)
            // and raised, naming where the first non-finite value appeared.
            check_finite: true,
        };
        let out = py.detach(|| -> PyResult<_> {
            let layout = layout_from(&offsets)?;
            self.lock()?.step(&layout, Features::Host(&f), &t, &m, &opts).map_err(err)
        })?;
        let loss = out.loss.unwrap_or(f32::NAN);
        let df = match out.grad_features {
            Some(g) => Some(PyArray1::from_vec(py, g).reshape(vec![n, d])?),
            None => None,
        };
        Ok((loss, df))
    }

    /// Pairwise translations `[R, 3]` (pair-t rows include the + e3).
    fn predict<'py>(
        &self,
        py: Python<'py>,
        features: PyReadonlyArrayDyn<'py, f32>,
        offsets: Vec<i64>,
    ) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
        let d = self.lock()?.config().feature_dim;
        let f = self.features(&features, d)?;
        let y = py.detach(|| -> PyResult<_> {
            let layout = layout_from(&offsets)?;
            self.lock()?.predict(&layout, Features::Host(&f)).map_err(err)
        })?;
        let rows = y.len() / 3;
        PyArray1::from_vec(py, y).reshape(vec![rows, 3])
    }

    /// Sets the engine optimizer's hyper-parameters (takes effect at the next step).
    fn set_adamw(&self, lr: f64, beta1: f64, beta2: f64, eps: f64, weight_decay: f64) -> PyResult<()> {
        let cfg = AdamWConfig { lr, beta1, beta2, eps, weight_decay };
        let mut h = self.lock()?;
        let mut check = h.config().clone();
        check.adamw = cfg;
        check.validate().map_err(err)?;
        h.set_adamw(cfg);
        Ok(())
    }

    /// AdamW steps the engine has applied.
    fn optimizer_steps(&self, py: Python<'_>) -> PyResult<u64> {
        py.detach(|| self.lock().map(|h| h.params().optimizer_state()))?.map(|(s, _)| s).map_err(err)
    }
}

/// Waits for the kernels the engines compile in the background (registered with `atexit`
/// by the package: a compile still running inside the driver at exit can crash the process).
#[pyfunction]
fn finish_background_compiles(py: Python<'_>) {
    py.detach(tgraph::gpu::finish_background_compiles);
}

#[pymodule]
fn _tgraph(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("TGraphError", m.py().get_type::<TGraphError>())?;
    m.add("TGraphDeviceError", m.py().get_type::<TGraphDeviceError>())?;
    m.add_class::<Head>()?;
    m.add_function(wrap_pyfunction!(build_targets, m)?)?;
    m.add_function(wrap_pyfunction!(metrics_json, m)?)?;
    m.add_function(wrap_pyfunction!(load_rig, m)?)?;
    m.add_function(wrap_pyfunction!(adapters_json, m)?)?;
    m.add_function(wrap_pyfunction!(finish_background_compiles, m)?)?;
    Ok(())
}
