//! Every head step is bitwise what it was. For a set of configurations (both representations,
//! fused and plain, the factorised and the naive first layer, odd and official widths, mixed
//! and uniform layouts) this records the last step's dispatch labels, in order, and the bits of
//! the loss, dL/dfeatures and the parameters over three steps, and compares them with
//! tests/fixtures/step_bits.tsv, which holds one block per adapter and kernel path.
//!
//! A refactor of the kernels or of the schedule that changes a label or a bit fails here;
//! one that changes them on purpose records the file again:
//! `TGRAPH_BLESS=1 cargo test --test step_bits` (and `TGRAPH_KERNELS=portable …` for the
//! portable path's block), then says why in its commit.
//!
//! On an adapter or path with no block in the file (another driver, a GPU), the bits cannot be
//! known in advance: the test then checks that two heads give the same labels and bits, and
//! says which block is missing.
mod common;
use common::*;
use tgraph::{BatchLayout, HeadConfig, HeadOptions, Repr, TGraphHead, Tape, Tensor};

const FIXTURE: &str = "tests/fixtures/step_bits.tsv";
const STEPS: usize = 3;

/// One configuration of the set.
struct Case {
    name: String,
    config: HeadConfig,
    options: HeadOptions,
    layout: BatchLayout,
}

fn cases() -> Vec<Case> {
    let mut out = Vec::new();
    let layouts =
        [("mixed", BatchLayout::new(&[0, 3, 7, 9], 9)), ("uniform-2x8", BatchLayout::uniform(2, 8))];
    for repr in [Repr::PairT, Repr::RelativeT] {
        for (lname, layout) in &layouts {
            for factorized in [true, false] {
                for fused in [true, false] {
                    let mut config = HeadConfig::new(6, 10, 7, repr);
                    config.factorized = factorized;
                    config.adamw.lr = 1e-2;
                    config.seed = 7;
                    out.push(Case {
                        name: format!(
                            "{repr} {lname} 6-10-7 {} {}",
                            if factorized { "factorised" } else { "naive" },
                            if fused { "fused" } else { "plain" }
                        ),
                        config,
                        options: HeadOptions { fused, fused_decode: fused },
                        layout: layout.as_ref().expect("a valid layout").clone(),
                    });
                }
            }
        }
    }
    // The official widths, where the dense layers take their tiled, split and vec4 kernels.
    for fused in [true, false] {
        let mut config = HeadConfig::official(Repr::PairT);
        config.seed = 7;
        out.push(Case {
            name: format!("pair-t uniform-2x8 official factorised {}", if fused { "fused" } else { "plain" }),
            config,
            options: HeadOptions { fused, fused_decode: fused },
            layout: BatchLayout::uniform(2, 8).expect("a valid layout"),
        });
    }
    out
}

/// What one case gives: the labels of its last step and the hashed bits of its results.
#[derive(Clone, Debug, PartialEq)]
struct Record {
    labels: Vec<String>,
    loss: String,
    df: String,
    params: String,
}

/// FNV-1a over the bits of `v`, as 16 hex digits.
fn hash(v: &[f32]) -> String {
    let mut h: u64 = 0xcbf29ce484222325;
    for x in v {
        for b in x.to_bits().to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(0x100000001b3);
        }
    }
    format!("{h:016x}")
}

fn run(case: &Case) -> Record {
    let e = engine();
    let mut head = TGraphHead::with_options(e, case.config.clone(), case.options).unwrap();
    let (cams, d) = (case.layout.num_cameras(), case.config.feature_dim);
    let rows = case.layout.num_rows(case.config.repr);
    let mut r = rng(11);
    let (features, _) = rand_vec(&mut r, cams * d);
    let (targets, _) = rand_vec(&mut r, rows * 3);
    let mask: Vec<f32> = (0..rows).map(|k| (k % 7 != 3) as u8 as f32).collect();
    let (mut labels, mut losses, mut dfs) = (Vec::new(), Vec::new(), Vec::new());
    for step in 0..STEPS {
        // The CPU path swaps a quickly compiled kernel for the best one once that has compiled
        // in the background (the same bits): the labels are the last step's, when every
        // kernel the step uses has compiled.
        e.finish_background_compiles();
        let mut cmds = e.commands("step bits");
        let mut tape = Tape::new(e);
        let f = tape.input(Tensor::from_host(e, &features, cams, d).unwrap(), true);
        let loss = head.record_loss(&mut tape, &mut cmds, f, &case.layout, &targets, &mask).unwrap();
        tape.backward(&mut cmds).unwrap();
        head.update(&mut cmds).unwrap();
        if step == STEPS - 1 {
            labels = cmds.dispatch_labels().iter().map(|s| s.to_string()).collect();
        }
        let (l, g) = (tape.value(loss).clone(), tape.grad(f).cloned().expect("dL/dfeatures"));
        cmds.submit().unwrap().wait().unwrap();
        losses.extend(l.to_host(e).unwrap());
        dfs.extend(g.to_host(e).unwrap());
    }
    Record {
        labels,
        loss: hash(&losses),
        df: hash(&dfs),
        params: hash(&head.params().flat_values().unwrap()),
    }
}

/// Which block of the fixture this engine reads: adapter, driver and kernel path.
fn block_key() -> String {
    let e = engine();
    let a = e.adapter();
    format!("{} | {} | {}", a.name, a.driver_info, e.linear_path().as_str())
}

/// The fixture's lines: `key \t case \t loss \t df \t params \t labels (space-separated)`.
fn read_fixture() -> Vec<(String, String, Record)> {
    // Only a first recording may start without the file.
    let text = match std::fs::read_to_string(FIXTURE) {
        Ok(t) => t,
        Err(_) if std::env::var_os("TGRAPH_BLESS").is_some() => String::new(),
        Err(e) => panic!("{FIXTURE}: {e}"),
    };
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split('\t').collect();
            assert_eq!(f.len(), 6, "{FIXTURE}: a line needs 6 tab-separated fields: {l}");
            let record = Record {
                loss: f[2].into(),
                df: f[3].into(),
                params: f[4].into(),
                labels: f[5].split(' ').map(String::from).collect(),
            };
            (f[0].to_string(), f[1].to_string(), record)
        })
        .collect()
}

fn write_fixture(lines: &[(String, String, Record)]) {
    let mut text = String::from(
        "# The head's step, bit for bit (tests/step_bits.rs). Recorded with TGRAPH_BLESS=1.\n\
         # adapter | driver | kernel path\tcase\tloss\tdL/dfeatures\tparameters\tdispatch labels\n",
    );
    for (key, case, r) in lines {
        text += &format!("{key}\t{case}\t{}\t{}\t{}\t{}\n", r.loss, r.df, r.params, r.labels.join(" "));
    }
    std::fs::write(FIXTURE, text).unwrap();
}

#[test]
fn every_head_step_gives_the_recorded_dispatches_and_bits() {
    let key = block_key();
    let got: Vec<(String, Record)> = cases().iter().map(|c| (c.name.clone(), run(c))).collect();
    let mut fixture = read_fixture();
    if std::env::var_os("TGRAPH_BLESS").is_some() {
        fixture.retain(|(k, _, _)| *k != key);
        fixture.extend(got.iter().map(|(c, r)| (key.clone(), c.clone(), r.clone())));
        write_fixture(&fixture);
        return;
    }
    let want: Vec<(&String, &Record)> =
        fixture.iter().filter(|(k, _, _)| *k == key).map(|(_, c, r)| (c, r)).collect();
    if want.is_empty() {
        eprintln!("{FIXTURE} has no block for `{key}`: checking run-to-run equality only");
        for c in cases() {
            assert_eq!(run(&c), got.iter().find(|(n, _)| *n == c.name).unwrap().1, "{}: run to run", c.name);
        }
        return;
    }
    assert_eq!(want.len(), got.len(), "{FIXTURE}: `{key}` has {} cases, the test {}", want.len(), got.len());
    for (name, r) in &got {
        let w =
            want.iter().find(|(c, _)| *c == name).unwrap_or_else(|| panic!("{FIXTURE}: no case `{name}`")).1;
        assert_eq!(r.labels, w.labels, "{name}: the step's dispatches changed");
        assert_eq!(
            (&r.loss, &r.df, &r.params),
            (&w.loss, &w.df, &w.params),
            "{name}: loss, dL/dF, parameters"
        );
    }
}
