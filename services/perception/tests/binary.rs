//! The cel-perception binary: `--help` lists the common flags; a configuration with an unknown key
//! exits with code 2 naming it. (Also makes `cargo test` build the binary the end-to-end tests
//! spawn.)

#[test]
fn the_binary_explains_itself_and_refuses_an_unknown_config_key() {
    cel_stage::testing::check_stage_binary(
        std::path::Path::new(env!("CARGO_BIN_EXE_cel-perception")),
        "perception",
    );
}
