//! Printing that survives a closed pipe: `volgrasp show … | head` closes stdout early, and
//! a command-line tool should then stop quietly (exit 0), not panic as `println!` does.

use std::fmt;
use std::io::{self, Write};

/// Writes to stdout; on a closed pipe ends the process with success, on another error
/// with a message.
pub fn stdout(args: fmt::Arguments) {
    if let Err(e) = io::stdout().lock().write_fmt(args) {
        if e.kind() == io::ErrorKind::BrokenPipe {
            std::process::exit(0);
        }
        let _ = writeln!(io::stderr(), "error: cannot write to standard output: {e}");
        std::process::exit(1);
    }
}

/// Writes to stderr, ignoring a closed pipe (progress is not worth failing a run for).
pub fn stderr(args: fmt::Arguments) {
    let _ = io::stderr().lock().write_fmt(args);
}

/// `print!` that stops quietly on a closed pipe.
macro_rules! out {
    ($($arg:tt)*) => { $crate::output::stdout(format_args!($($arg)*)) };
}

/// `println!` that stops quietly on a closed pipe.
macro_rules! outln {
    () => { $crate::output::stdout(format_args!("\n")) };
    ($($arg:tt)*) => { $crate::output::stdout(format_args!("{}\n", format_args!($($arg)*))) };
}

/// `eprintln!` that ignores a closed pipe.
macro_rules! errln {
    ($($arg:tt)*) => { $crate::output::stderr(format_args!("{}\n", format_args!($($arg)*))) };
}

pub(crate) use {errln, out, outln};
