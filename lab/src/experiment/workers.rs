//! Trainings run at once: one engine (its own device and queue on the same adapter) per
//! worker thread, jobs taken in a fixed order, results returned in job order.
//!
//! On lavapipe most of a small model's dispatches run on one CPU thread, so one training
//! leaves the other cores idle; two trainings at once on two cores finish in little more
//! than the time of one. A training touches only its own engine and reads the shared data,
//! and every kernel is deterministic, so what a job returns does not depend on how many
//! workers there are or which one ran it (tested: one worker and two give bitwise the same
//! runs).
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Mutex, PoisonError};
use tgraph::gpu::Engine;
use tgraph::{Error, Result};

/// Runs `work(engine, worker, job)` for every job on `engines.len()` threads; worker `w` uses
/// `engines[w]`. Jobs start in the order given (put the longest first). The first error stops
/// the jobs not yet started and is returned; otherwise the results in job order. A job that
/// panics (a bug) stops the others the same way, and its panic is resumed on the caller's
/// thread.
pub fn run_jobs<J, R, F>(engines: &[Engine], jobs: &[J], work: F) -> Result<Vec<R>>
where
    J: Sync,
    R: Send,
    F: Fn(&Engine, usize, &J) -> Result<R> + Sync,
{
    if engines.is_empty() {
        return Err(Error::InvalidInput("at least one engine (worker) is needed".into()));
    }
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let results: Mutex<Vec<Option<R>>> = Mutex::new((0..jobs.len()).map(|_| None).collect());
    let first_error: Mutex<Option<(usize, Failure)>> = Mutex::new(None);
    let workers = engines.len().min(jobs.len()).max(1);
    std::thread::scope(|scope| {
        for (w, engine) in engines.iter().enumerate().take(workers) {
            let (next, failed, results, first_error, work) = (&next, &failed, &results, &first_error, &work);
            scope.spawn(move || loop {
                if failed.load(Ordering::SeqCst) {
                    return;
                }
                let k = next.fetch_add(1, Ordering::SeqCst);
                let Some(job) = jobs.get(k) else { return };
                // A panic in a job (a bug) stops the others instead of leaving them running.
                let out =
                    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(engine, w, job))) {
                        Ok(Ok(r)) => Ok(r),
                        Ok(Err(e)) => Err(Failure::Error(e)),
                        Err(payload) => Err(Failure::Panic(payload)),
                    };
                match out {
                    Ok(r) => {
                        if let Ok(mut v) = results.lock() {
                            v[k] = Some(r);
                        }
                    }
                    Err(e) => {
                        failed.store(true, Ordering::SeqCst);
                        if let Ok(mut slot) = first_error.lock() {
                            // Keep the error of the earliest job, so the message does not
                            // depend on which worker failed first.
                            if slot.as_ref().is_none_or(|(j, _)| k < *j) {
                                *slot = Some((k, e));
                            }
                        }
                        return;
                    }
                }
            });
        }
    });
    match first_error.into_inner().unwrap_or_else(PoisonError::into_inner) {
        Some((_, Failure::Error(e))) => return Err(e),
        Some((_, Failure::Panic(payload))) => std::panic::resume_unwind(payload),
        None => {}
    }
    // No job failed, so each stored its result (the locks are never held across a panic).
    let results = results.into_inner().unwrap_or_else(PoisonError::into_inner);
    Ok(results
        .into_iter()
        .enumerate()
        .map(|(k, r)| r.unwrap_or_else(|| panic!("job {k} produced no result")))
        .collect())
}

/// Why a job stopped: its error, or its panic's payload (resumed on the caller's thread).
enum Failure {
    Error(Error),
    Panic(Box<dyn std::any::Any + Send>),
}
