//! The README stays true: its embedding code is the example's, and CI runs its test command.
use std::path::Path;

fn read(p: &str) -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join(p)).unwrap()
}

/// The first fenced block after `heading` (with its language tag).
fn block_after(text: &str, heading: &str, lang: &str) -> String {
    let at = text.find(heading).unwrap_or_else(|| panic!("README has no {heading:?}"));
    let fence = format!("```{lang}\n");
    let start = text[at..].find(&fence).map(|i| at + i + fence.len()).expect("no code block");
    let end = text[start..].find("\n```").map(|i| start + i).expect("unterminated block");
    text[start..end].to_string()
}

#[test]
fn the_embedding_section_is_the_example() {
    let readme = read("README.md");
    let example = read("examples/embed.rs");
    let code = block_after(&readme, "## Embedding tgraph in your training loop", "rust");
    assert!(code.lines().count() > 40, "the section should show the example's code");
    assert!(example.contains(&code), "README's embedding code differs from examples/embed.rs");
}

#[test]
fn ci_runs_the_quick_start_test_command() {
    let readme = read("README.md");
    let quick = block_after(&readme, "## Quick start", "sh");
    let lines: Vec<&str> = quick.lines().collect();
    assert_eq!(lines.len(), 2, "the quick start is two commands");
    let ci = read(".ci/run");
    assert!(ci.lines().any(|l| l.trim() == lines[1].trim()), ".ci/run does not run {:?}", lines[1]);
    assert!(
        ci.contains("install-lavapipe.sh")
            && read("scripts/install-lavapipe.sh").contains("mesa-vulkan-drivers")
    );
}
