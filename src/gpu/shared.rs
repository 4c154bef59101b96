//! One engine per adapter choice for the whole process, for embedders that open heads in
//! many places (the Python package): heads on the same adapter share its device, compiled
//! pipelines and buffer pool, since opening an engine compiles every kernel. A device that
//! was lost (a GPU reset, a destroyed device) is not handed out again: the next call opens a
//! fresh engine, so a long-lived process recovers without a restart. Heads made earlier keep
//! their lost engine and fail with `Error::DeviceLost`.
use super::context::{AdapterChoice, Engine, EngineOptions};
use crate::error::Result;
use std::sync::Mutex;

static ENGINES: Mutex<Vec<(String, Engine)>> = Mutex::new(Vec::new());

/// The key of a choice.
fn key(choice: &AdapterChoice) -> String {
    match choice {
        AdapterChoice::Best => "best".to_string(),
        AdapterChoice::Named(n) => format!("name:{n}"),
        AdapterChoice::Index(k) => format!("index:{k}"),
    }
}

/// The process's engine for `choice`: the cached one while its device is alive, else a new
/// one (cached in its place).
pub fn shared_engine(choice: AdapterChoice) -> Result<Engine> {
    shared_engine_with(EngineOptions { adapter: choice, ..Default::default() })
}

/// [`shared_engine`] with every option: one engine per adapter choice and options (other
/// kernels or limits open another engine).
pub fn shared_engine_with(opts: EngineOptions) -> Result<Engine> {
    let rest = EngineOptions { adapter: AdapterChoice::Best, ..opts.clone() };
    let key = format!("{} {rest:?}", key(&opts.adapter));
    let mut cache = ENGINES.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    cache.retain(|(_, e)| !e.is_lost());
    if let Some((_, e)) = cache.iter().find(|(k, _)| *k == key) {
        return Ok(e.clone());
    }
    let engine = Engine::with_options(opts)?;
    cache.push((key, engine.clone()));
    Ok(engine)
}
