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
    assert!(code.lines().count() > 25, "the section should show the example's code");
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

/// Every relative link of the README and of the pages in docs/ and results/ names a file that
/// exists (anchors are not checked): moving a page or a result breaks no link unseen.
#[test]
fn every_relative_link_in_the_docs_resolves() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut pages = vec![root.join("README.md"), root.join("results/README.md")];
    for dir in ["docs"] {
        for e in std::fs::read_dir(root.join(dir)).unwrap().flatten() {
            if e.path().extension().is_some_and(|x| x == "md") {
                pages.push(e.path());
            }
        }
    }
    let mut broken = Vec::new();
    for page in &pages {
        let text = std::fs::read_to_string(page).unwrap();
        for (i, _) in text.match_indices("](") {
            let rest = &text[i + 2..];
            let Some(end) = rest.find(')') else { continue };
            let target = rest[..end].split('#').next().unwrap_or("").trim();
            if target.is_empty() || target.contains("://") || target.starts_with("mailto:") {
                continue;
            }
            if !page.parent().unwrap().join(target).exists() {
                broken.push(format!("{}: {target}", page.strip_prefix(root).unwrap().display()));
            }
        }
    }
    assert!(pages.len() > 10, "found only {} pages", pages.len());
    assert!(broken.is_empty(), "links to missing files:\n{}", broken.join("\n"));
}
