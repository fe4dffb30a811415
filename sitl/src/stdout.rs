//! Printing a command's result to standard output, for the command-line tools.
//!
//! `println!` panics when the reader has gone (`crossroom-sitl spec --room rc2:3 | head`).
//! A closed pipe only means nobody reads the rest, so [`print`] stops quietly instead;
//! any other write error is returned.

use std::io::{ErrorKind, Write};

/// Write `text` and a newline to standard output. A closed pipe is not an error.
pub fn print(text: &str) -> std::io::Result<()> {
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.write_all(b"\n")).and_then(|()| out.flush()) {
        Err(e) if e.kind() == ErrorKind::BrokenPipe => Ok(()),
        r => r,
    }
}

/// `println!` through [`print`]: formats its arguments and returns [`print`]'s result, so a
/// closed pipe stops the output quietly instead of panicking.
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {
        $crate::stdout::print(&::std::format!($($arg)*))
    };
}
