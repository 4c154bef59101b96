//! Waiting for the GPU: every wait in the engine is a future, so that on the web (where the
//! browser delivers a buffer mapping or an adapter only after the page's own code has
//! returned to its event loop) nothing blocks or spins. On native targets the blocking API
//! is these same futures run to completion by [`block_on`]; there they are ready as soon as
//! `Device::poll` has waited, so the wrapper never parks for long.
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll, Waker};

/// The receiving half of a one-value channel: a future that resolves to the value the
/// [`Sender`] sends, or to `None` if the sender is dropped without sending (a wgpu callback
/// that never runs).
pub(crate) struct Receiver<T> {
    slot: Arc<Mutex<Slot<T>>>,
}

/// The sending half; `send` consumes it.
pub(crate) struct Sender<T> {
    slot: Arc<Mutex<Slot<T>>>,
}

struct Slot<T> {
    value: Option<T>,
    closed: bool,
    waker: Option<Waker>,
}

/// A one-value channel for a callback to hand its result to an `async` caller.
pub(crate) fn oneshot<T>() -> (Sender<T>, Receiver<T>) {
    let slot = Arc::new(Mutex::new(Slot { value: None, closed: false, waker: None }));
    (Sender { slot: slot.clone() }, Receiver { slot })
}

impl<T> Sender<T> {
    pub(crate) fn send(self, value: T) {
        if let Ok(mut s) = self.slot.lock() {
            s.value = Some(value);
        }
        // Drop wakes the receiver.
    }
}

impl<T> Drop for Sender<T> {
    fn drop(&mut self) {
        let waker = self.slot.lock().ok().and_then(|mut s| {
            s.closed = true;
            s.waker.take()
        });
        if let Some(w) = waker {
            w.wake();
        }
    }
}

impl<T> Future for Receiver<T> {
    type Output = Option<T>;
    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<T>> {
        let Ok(mut s) = self.slot.lock() else {
            return Poll::Ready(None);
        };
        if let Some(v) = s.value.take() {
            return Poll::Ready(Some(v));
        }
        if s.closed {
            return Poll::Ready(None);
        }
        s.waker = Some(cx.waker().clone());
        Poll::Pending
    }
}

/// Runs a future to completion on this thread: the blocking API's one wrapper over the
/// async one. Native only; the web has no blocking API.
#[cfg(not(target_arch = "wasm32"))]
pub(crate) fn block_on<F: Future>(f: F) -> F::Output {
    pollster::block_on(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sent_value_arrives_and_a_dropped_sender_closes() {
        let (tx, rx) = oneshot();
        tx.send(7u32);
        assert_eq!(block_on(rx), Some(7));
        let (tx, rx) = oneshot::<u32>();
        drop(tx);
        assert_eq!(block_on(rx), None);
    }

    #[test]
    fn a_value_sent_from_another_thread_wakes_the_waiting_receiver() {
        let (tx, rx) = oneshot();
        let t = std::thread::spawn(move || {
            std::thread::sleep(std::time::Duration::from_millis(20));
            tx.send("done");
        });
        assert_eq!(block_on(rx), Some("done"));
        t.join().unwrap();
    }
}
