//! Every accuracy tool explains itself: `--help` succeeds and names the document that holds its
//! table.

const TOOLS: [(&str, &str); 8] = [
    (
        env!("CARGO_BIN_EXE_cel-eval-sfc"),
        "docs/perception-eval.md",
    ),
    (
        env!("CARGO_BIN_EXE_cel-eval-sfc-synthetic"),
        "docs/perception.md",
    ),
    (
        env!("CARGO_BIN_EXE_cel-eval-sfc-photos"),
        "docs/perception.md",
    ),
    (
        env!("CARGO_BIN_EXE_cel-explain-sfc"),
        "docs/perception-eval.md",
    ),
    (env!("CARGO_BIN_EXE_cel-eval-scm"), "docs/memory.md"),
    (
        env!("CARGO_BIN_EXE_cel-eval-scm-synthetic"),
        "docs/memory.md",
    ),
    (
        env!("CARGO_BIN_EXE_cel-calibrate-distractors"),
        "docs/scenarios.md",
    ),
    (env!("CARGO_BIN_EXE_cel-eval-bounds"), "docs/scenarios.md"),
];

#[test]
fn every_tool_says_what_it_measures_and_where_its_table_is() {
    for (tool, doc) in TOOLS {
        let out = std::process::Command::new(tool)
            .arg("--help")
            .output()
            .expect("the tool runs");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{tool} --help failed");
        // clap wraps long help; the path itself is never split.
        assert!(
            text.contains(doc),
            "{tool} --help does not name {doc}:\n{text}"
        );
    }
}
