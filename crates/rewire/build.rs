//! Records the git commit the rewire binary is built from (REWIRE_RUN_COMMIT), dirty when any
//! crate or the protocol differs from it: experiment records name the attack, proxy and
//! learner code that ran.

#[path = "../rewire-learner/build_commit.rs"]
mod build_commit;

fn main() {
    build_commit::stamp(
        env!("CARGO_MANIFEST_DIR"),
        "REWIRE_RUN_COMMIT",
        &["crates", "proto"],
    );
}
