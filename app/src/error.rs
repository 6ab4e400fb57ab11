//! The error every stage raises for input or settings the user can fix (exit code 2 in the
//! CLI); anything else (a bug, a full disk) travels as the library error it came from.

/// An error the user can fix (bad input or usage): the CLI exits with code 2.
#[derive(Debug)]
pub struct UserError(pub String);

impl std::fmt::Display for UserError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for UserError {}

impl UserError {
    /// Always: it is the error raised for bad input or usage.
    pub fn is_user_error(&self) -> bool {
        true
    }
}

/// Whether the user can fix the error at the end of a chain: what the first error in it that
/// knows (one of evrecon's own types: this crate's [`UserError`] or an error of evrecon-core,
/// -model, -recon or -sim, each crate asked through its own `user_fault`) says; `false` when
/// none does (I/O, candle or serde errors on their own are the machine's or a bug). The CLI
/// exits with 2 where this is true, else 1.
pub fn is_user_error(err: &anyhow::Error) -> bool {
    err.chain().find_map(user_fault).unwrap_or(false)
}

/// What one error says about who can fix it; `None` for errors of other crates.
fn user_fault(cause: &(dyn std::error::Error + 'static)) -> Option<bool> {
    if cause.is::<UserError>() {
        return Some(true);
    }
    // Each crate knows its own types and evrecon-core's (which the others wrap).
    evrecon_model::ModelError::user_fault(cause).or_else(|| evrecon_recon::Error::user_fault(cause)).or_else(|| evrecon_sim::SimError::user_fault(cause))
}

/// Shorthand for failing with a [`UserError`].
pub fn user_error(msg: impl Into<String>) -> anyhow::Error {
    anyhow::Error::new(UserError(msg.into()))
}
