//! Library failures rendered in the tools' words: each [`Setting`] a
//! remedy names becomes the flag that sets it.

use voxsim::advice::{Failure, Setting};

/// The flag that sets a library setting a failure names.
pub fn flag_of(s: Setting) -> String {
    match s {
        Setting::MaxIter => "--max-iter",
        Setting::Tol => "--tol",
        Setting::Ncv => "--ncv",
        Setting::Sigma => "--sigma",
        Setting::DirectSolver => "--solver direct",
        // The tools' flags are the settings' field names, kebab-cased.
        Setting::Field(name) => return format!("--{}", name.replace('_', "-")),
        Setting::Choice(name, value) => return format!("--{} {value}", name.replace('_', "-")),
        Setting::Key(name) => return format!("{name} (--{})", name.replace('_', "-")),
    }
    .to_string()
}

/// `{e:#}` with every library [`Failure`] in the chain naming its settings
/// by the tools' flags.
pub fn with_flags(e: &anyhow::Error) -> String {
    if !e.chain().any(|c| c.downcast_ref::<Failure>().is_some()) {
        return format!("{e:#}");
    }
    e.chain()
        .map(|c| match c.downcast_ref::<Failure>() {
            Some(f) => f.render(flag_of),
            None => c.to_string(),
        })
        .collect::<Vec<_>>()
        .join(": ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn library_failures_name_the_tools_flags_inside_their_context() {
        use anyhow::Context as _;
        let failure = Failure::new("did not converge: raise ")
            .setting(Setting::MaxIter)
            .text(" or use ")
            .setting(Setting::DirectSolver);
        let e = Err::<(), _>(anyhow::Error::from(failure))
            .context("system.h5")
            .unwrap_err();
        assert_eq!(
            with_flags(&e),
            "system.h5: did not converge: raise --max-iter or use --solver direct"
        );
        let named = Failure::of("voxel_size", " 0: expected a positive length; or use ")
            .setting(Setting::Choice("scheme", "implicit"))
            .text(", ")
            .setting(Setting::Key("frame_interval"));
        assert_eq!(
            with_flags(&anyhow::Error::from(named)),
            "--voxel-size 0: expected a positive length; or use --scheme implicit, frame_interval (--frame-interval)"
        );
        // Other errors print as before.
        let plain = anyhow::anyhow!("bad").context("f.h5");
        assert_eq!(with_flags(&plain), "f.h5: bad");
    }
}
