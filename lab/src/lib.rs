//! The tgraph lab: everything around the engine that an embedder does not need — the
//! T-Graph experiment (does the branch help a pose estimator?), the kernel and step
//! benchmark, the PyTorch parity runner, PNG plots — and the `tgraph` command line built on
//! them. The engine itself is the `tgraph` crate.
pub mod bench;
pub mod experiment;
pub mod plot;
pub mod replay;

#[cfg(test)]
mod tests {
    use std::path::Path;

    fn sources(dir: &Path, out: &mut Vec<(String, String)>) {
        for entry in std::fs::read_dir(dir).expect("a source folder is readable").flatten() {
            let path = entry.path();
            if path.is_dir() {
                sources(&path, out);
            } else if path.extension().is_some_and(|x| x == "rs") {
                let text = std::fs::read_to_string(&path).expect("a source file is readable");
                out.push((path.display().to_string(), text));
            }
        }
    }

    /// The lab, the Python package and tgraph-burn are built on the engine's API alone: the
    /// engine's `internals` (kernel families and their reflection, for the engine's own
    /// tests) are not theirs to use. The compiler keeps them out of private modules.
    #[test]
    fn the_lab_python_and_burn_use_only_the_engines_api() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut files = Vec::new();
        for dir in ["lab/src", "lab/tests", "python/src", "burn/src", "burn/tests"] {
            sources(&root.join(dir), &mut files);
        }
        assert!(files.len() > 20, "read only {} files", files.len());
        let needle = ["tgraph::", "internals"].concat();
        let offenders: Vec<&str> =
            files.iter().filter(|(_, text)| text.contains(&needle)).map(|(p, _)| p.as_str()).collect();
        assert!(offenders.is_empty(), "{needle} used in {offenders:?}");
    }
}
