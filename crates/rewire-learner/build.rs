//! Records the git commit the learner binary is built from (REWIRE_BUILD_COMMIT): its
//! summaries and checkpoints name the learner's code.

#[path = "build_commit.rs"]
mod build_commit;

fn main() {
    build_commit::stamp(
        env!("CARGO_MANIFEST_DIR"),
        "REWIRE_BUILD_COMMIT",
        &["crates/rewire-learner", "crates/rewire-nn"],
    );
}
