//! The process-wide engine cache (`tgraph::gpu::shared_engine`, what the Python package opens
//! its heads on): one engine per adapter choice, and a lost device replaced by a fresh engine
//! instead of being handed out again. Its own test binary, because it destroys the cached
//! device.
use tgraph::gpu::{shared_engine, AdapterChoice};
use tgraph::{Error, HeadConfig, Repr, TGraphHead};

/// A head opens on the engine and a tensor makes the round trip.
fn a_head_runs_on(e: &tgraph::Engine) -> tgraph::Result<()> {
    TGraphHead::new(e, HeadConfig::new(4, 8, 4, Repr::PairT))?;
    let t = tgraph::Tensor::from_host(e, &[1.0; 8], 2, 4)?;
    assert_eq!(t.to_host(e)?, vec![1.0; 8]);
    Ok(())
}

#[test]
fn one_engine_per_choice_and_a_lost_device_is_replaced() {
    let a = shared_engine(AdapterChoice::from_env())
        .unwrap_or_else(|e| panic!("no usable GPU adapter for the tests: {e}"));
    let b = shared_engine(AdapterChoice::from_env()).unwrap();
    assert!(a.same_device(&b), "the same choice must share one engine");
    assert!(!a.is_lost());
    a_head_runs_on(&a).unwrap();

    a.device().destroy();
    a.wait().ok(); // lets the device-lost callback run
    assert!(a.is_lost(), "a destroyed device must read as lost");
    let err = a_head_runs_on(&a).unwrap_err();
    assert!(matches!(err, Error::DeviceLost { .. } | Error::Validation { .. } | Error::Readback(_)), "{err}");

    let c = shared_engine(AdapterChoice::from_env()).unwrap();
    assert!(!c.same_device(&a), "a lost engine was handed out again");
    assert!(!c.is_lost());
    a_head_runs_on(&c).unwrap();
    assert!(c.same_device(&shared_engine(AdapterChoice::from_env()).unwrap()));
}
