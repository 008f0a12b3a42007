//! The command line's commands that have a file of their own.

pub mod import;
