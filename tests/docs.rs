//! The docs name the tests that back their claims (`learner/tests/service.rs::a_test_name`);
//! these checks keep every such name pointing at a test that exists, and every row of a table
//! with a "test" column naming one.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// README.md and every Markdown file under docs/, with their text.
fn markdown() -> Vec<(PathBuf, String)> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else if p.extension().is_some_and(|x| x == "md") {
                out.push(p);
            }
        }
    }
    let mut files = vec![root().join("README.md")];
    walk(&root().join("docs"), &mut files);
    files.sort();
    files
        .into_iter()
        .map(|p| {
            let text = std::fs::read_to_string(&p).unwrap();
            (p, text)
        })
        .collect()
}

/// Every backticked `path/to/file.rs::name` in `text`, as (file, name).
fn test_refs(text: &str) -> Vec<(String, String)> {
    text.split('`')
        .skip(1)
        .step_by(2)
        .filter_map(|code| {
            let (file, name) = code.split_once(".rs::")?;
            let ident = name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
            (ident && !name.is_empty() && !file.contains(' '))
                .then(|| (format!("{file}.rs"), name.to_string()))
        })
        .collect()
}

#[test]
fn every_test_the_docs_name_exists_in_the_file_they_name() {
    let mut checked = 0;
    let mut missing = Vec::new();
    for (doc, text) in markdown() {
        for (file, name) in test_refs(&text) {
            checked += 1;
            let src = std::fs::read_to_string(root().join(&file)).unwrap_or_default();
            if !src.contains(&format!("fn {name}(")) {
                missing.push(format!("{}: {file}::{name}", doc.display()));
            }
        }
    }
    assert!(
        missing.is_empty(),
        "named but not found:\n{}",
        missing.join("\n")
    );
    // The bad-input and limits tables alone name more than 25.
    assert!(checked > 25, "only {checked} test names found in the docs");
}

#[test]
fn every_row_of_a_table_with_a_test_column_names_a_test() {
    let mut tables = 0;
    for (doc, text) in markdown() {
        let mut in_table = false;
        for line in text.lines() {
            let cells: Vec<&str> = line.trim().trim_matches('|').split('|').collect();
            if !line.starts_with('|') {
                in_table = false;
            } else if cells.last().is_some_and(|c| c.trim() == "test") {
                in_table = true;
                tables += 1;
            } else if in_table && !line.starts_with("|---") {
                let last = cells.last().copied().unwrap_or("");
                assert!(
                    !test_refs(last).is_empty(),
                    "{}: a row names no test: {line}",
                    doc.display()
                );
            }
        }
    }
    // docs/service.md's bad input and docs/security.md's bounds.
    assert!(tables >= 2, "only {tables} tables with a test column");
}

#[test]
fn a_test_reference_is_read_as_file_and_name() {
    assert_eq!(
        test_refs("see `tests/cli.rs::a_b` and `x::y` and `a.rs::not a name`"),
        [("tests/cli.rs".to_string(), "a_b".to_string())]
    );
}
