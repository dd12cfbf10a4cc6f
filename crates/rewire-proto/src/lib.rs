//! Generated code for the rewire wire protocol (proto/rewire/v1). Nothing hand-written lives here.
#![forbid(unsafe_code)]

/// `rewire.v1`: every rewire service (Env, Attack, Learner) and its messages.
pub mod v1 {
    #![allow(missing_docs, clippy::all)]
    tonic::include_proto!("rewire.v1");
}

/// Encoded FileDescriptorSet of every rewire proto, for tonic-reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("rewire_descriptor");
