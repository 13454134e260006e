//! Numerical failures that say what to change, in the caller's words.
//!
//! A solver that gives up (ARPACK, multigrid PCG, LOBPCG) names its
//! remedies by the setting they change, not by a command-line flag: the
//! library does not know its callers' flags. A [`Failure`] keeps its text
//! and the settings apart; its `Display` names the settings as the
//! library's own fields (`max_iter`, `tol`, ...), and a tool renders it
//! with its flags through [`Failure::render`].

use std::fmt;

/// A solver setting a remedy changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Setting {
    /// The iteration (or restart) limit.
    MaxIter,
    /// The convergence tolerance.
    Tol,
    /// ARPACK's Lanczos basis size.
    Ncv,
    /// The shift of a shift-invert eigen solve.
    Sigma,
    /// Choosing the sparse direct solver instead of multigrid.
    DirectSolver,
    /// Any other setting, by its name in snake case (`fill`, `dt`,
    /// `voxel_size`); a tool writes the flag that sets it.
    Field(&'static str),
    /// A setting with the value a remedy picks (`scheme`, `implicit`).
    Choice(&'static str, &'static str),
    /// A scenario file's key that a tool's flag can also set
    /// (`frame_interval`); tools name both.
    Key(&'static str),
}

impl Setting {
    /// The library's name of the setting.
    pub fn name(self) -> String {
        match self {
            Setting::MaxIter => "max_iter".into(),
            Setting::Tol => "tol".into(),
            Setting::Ncv => "ncv".into(),
            Setting::Sigma => "sigma".into(),
            Setting::DirectSolver => "the direct solver".into(),
            Setting::Field(name) | Setting::Key(name) => name.into(),
            Setting::Choice(name, value) => format!("{name} = {value}"),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
enum Part {
    Text(String),
    Setting(Setting),
}

/// A failure message: text with the settings it names kept apart.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Failure {
    parts: Vec<Part>,
}

impl Failure {
    pub fn new(text: impl Into<String>) -> Self {
        Failure {
            parts: vec![Part::Text(text.into())],
        }
    }

    /// Append text.
    pub fn text(mut self, text: impl Into<String>) -> Self {
        self.parts.push(Part::Text(text.into()));
        self
    }

    /// Append the name of a setting.
    pub fn setting(mut self, s: Setting) -> Self {
        self.parts.push(Part::Setting(s));
        self
    }

    /// An error's message to extend, its settings kept when it is a
    /// [`Failure`].
    pub fn from_error(e: &anyhow::Error) -> Self {
        match e.downcast_ref::<Failure>() {
            Some(f) if e.chain().count() == 1 => f.clone(),
            _ => Failure::new(format!("{e:#}")),
        }
    }

    /// A failure that starts with a setting's name: "`field` `text`".
    pub fn of(field: &'static str, text: impl Into<String>) -> Self {
        Failure::new("").setting(Setting::Field(field)).text(text)
    }

    /// The message with each setting written as `name(setting)`.
    pub fn render(&self, name: impl Fn(Setting) -> String) -> String {
        self.parts
            .iter()
            .map(|p| match p {
                Part::Text(t) => t.clone(),
                Part::Setting(s) => name(*s),
            })
            .collect()
    }

    /// The settings it names, in order (repeats kept).
    pub fn settings(&self) -> Vec<Setting> {
        self.parts
            .iter()
            .filter_map(|p| match p {
                Part::Setting(s) => Some(*s),
                Part::Text(_) => None,
            })
            .collect()
    }
}

/// An iteration limit of at least one, or the failure naming it.
pub fn check_max_iter(max_iter: usize) -> Result<(), Failure> {
    if max_iter == 0 {
        return Err(Failure::new("")
            .setting(Setting::MaxIter)
            .text(" must be at least 1"));
    }
    Ok(())
}

/// A relative tolerance in (0, 1), or the failure naming it; `what` says
/// which residual it bounds.
pub fn check_unit_tol(tol: f64, what: &str) -> Result<(), Failure> {
    if !(tol.is_finite() && tol > 0.0 && tol < 1.0) {
        return Err(Failure::new("")
            .setting(Setting::Tol)
            .text(format!(" {tol}: expected {what} in (0, 1)")));
    }
    Ok(())
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.render(Setting::name))
    }
}

impl std::error::Error for Failure {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn named_settings_and_extended_errors_keep_their_parts() {
        let f = Failure::of("voxel_size", ": too small; try ")
            .setting(Setting::Choice("scheme", "implicit"))
            .text(" or ")
            .setting(Setting::Key("frame_interval"));
        assert_eq!(
            f.to_string(),
            "voxel_size: too small; try scheme = implicit or frame_interval"
        );
        let e = anyhow::Error::from(f.clone());
        let extended = Failure::from_error(&e).text(" (more)");
        assert_eq!(extended.settings(), f.settings());
        assert_eq!(extended.to_string(), format!("{f} (more)"));
        // Context is text: the chain is written out whole.
        let wrapped = e.context("file.h5");
        assert!(Failure::from_error(&wrapped).settings().is_empty());
        assert!(Failure::from_error(&wrapped)
            .to_string()
            .starts_with("file.h5: voxel_size"));
    }

    #[test]
    fn settings_are_named_by_the_caller() {
        let f = Failure::new("did not converge in ")
            .setting(Setting::MaxIter)
            .text(" 5 iterations: raise ")
            .setting(Setting::MaxIter)
            .text(" or use ")
            .setting(Setting::DirectSolver);
        assert_eq!(
            f.to_string(),
            "did not converge in max_iter 5 iterations: raise max_iter or use the direct solver"
        );
        let flags = f.render(|s| match s {
            Setting::MaxIter => "--max-iter".into(),
            _ => "--solver direct".into(),
        });
        assert_eq!(
            flags,
            "did not converge in --max-iter 5 iterations: raise --max-iter or use --solver direct"
        );
        assert_eq!(
            f.settings(),
            [Setting::MaxIter, Setting::MaxIter, Setting::DirectSolver]
        );
    }
}
