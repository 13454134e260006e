//! Schema io: see docs/formats.md.
