//! The cel-policy binary: `--help` lists the common flags; a configuration with an unknown key
//! exits with code 2 naming it. (Also makes `cargo test` build the binary the end-to-end tests
//! spawn.)

#[test]
fn the_binary_explains_itself_and_refuses_an_unknown_config_key() {
    cel_stage::testing::check_stage_binary(
        std::path::Path::new(env!("CARGO_BIN_EXE_cel-policy")),
        "policy",
    );
}

/// A transformer's weights in a pipeline whose policy is an MLP (the default architecture), and
/// an MLP's in one configured for the transformer: the stage refuses to start (exit 2, a usage
/// error) and names both architectures and the file.
#[test]
fn weights_of_another_architecture_stop_the_stage_with_exit_2_naming_both() {
    use cel_policy::qnet::QNetwork;
    use cel_policy::transformer::{TransformerConfig, TransformerQ};
    use shared_types::{NUM_ACTIONS, POLICY_STATE_DIM};
    let dir = std::env::temp_dir().join(format!("cel-policy-arch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch dir");
    let transformer = dir.join("si.celq");
    let t = TransformerQ::new(&TransformerConfig::default(), NUM_ACTIONS, 1).unwrap();
    cel_policy::weights::save(&transformer, &t, POLICY_STATE_DIM).unwrap();
    let mlp = dir.join("ea.celq");
    let m = QNetwork::new(&[POLICY_STATE_DIM, 8, NUM_ACTIONS], 1);
    cel_policy::weights::save(&mlp, &m, POLICY_STATE_DIM).unwrap();
    for (i, (weights, extra, found, expected)) in [
        (&transformer, "", "transformer", "mlp"),
        (
            &mlp,
            "architecture = \"transformer\"\n",
            "mlp",
            "transformer",
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let cfg = dir.join(format!("c{i}.toml"));
        std::fs::write(
            &cfg,
            format!("[stage]\n{extra}weights = \"{}\"\n", weights.display()),
        )
        .unwrap();
        let domain = format!("arch{i}x{}", std::process::id());
        let binary = std::path::Path::new(env!("CARGO_BIN_EXE_cel-policy"));
        let o = cel_stage::testing::run_with_config(binary, &domain, &cfg);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "stderr: {stderr}");
        assert!(
            stderr.contains(&format!("holds a {found} network"))
                && stderr.contains(&format!("architecture = \"{expected}\""))
                && stderr.contains(&weights.display().to_string()),
            "{stderr}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
