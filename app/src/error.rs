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

/// Shorthand for failing with a [`UserError`].
pub fn user_error(msg: impl Into<String>) -> anyhow::Error {
    anyhow::Error::new(UserError(msg.into()))
}
