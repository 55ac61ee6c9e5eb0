//! The binaries' standard output and error. `println!` panics when its reader has gone away
//! (`envs list | head -1`); [`outln!`](crate::outln) and [`out!`](crate::out) end the process
//! quietly instead, with the status a shell reports for a program stopped by SIGPIPE, and turn
//! any other write error into a one-line message and status 1. The binaries print their
//! summaries after their files are written (atomically), so stopping there loses nothing.
//! `eprintln!` panics the same way; [`errln!`](crate::errln) drops a line that standard error
//! cannot take (there is nowhere left to say so), so a closed stderr neither stops a long run
//! nor turns an error's status 1 into a panic's 101.

use std::io::Write;

/// The exit status for a reader that has gone away: 128 + SIGPIPE, as a shell reports for
/// programs the signal stops.
pub const BROKEN_PIPE_STATUS: i32 = 141;

/// `println!` on standard output, ending the process on a write error (see the module).
#[macro_export]
macro_rules! outln {
    () => {
        $crate::output::emit(format_args!("\n"))
    };
    ($($arg:tt)*) => {
        $crate::output::emit(format_args!("{}\n", format_args!($($arg)*)))
    };
}

/// `print!` on standard output, ending the process on a write error (see the module).
#[macro_export]
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::output::emit(format_args!($($arg)*))
    };
}

/// `eprintln!` that drops the line when standard error cannot take it (see the module).
#[macro_export]
macro_rules! errln {
    ($($arg:tt)*) => {
        $crate::output::emit_error(format_args!("{}\n", format_args!($($arg)*)))
    };
}

/// Writes `args` to standard error, dropping them if that fails (see the module).
pub fn emit_error(args: std::fmt::Arguments) {
    let _ = std::io::stderr().lock().write_fmt(args);
}

/// Writes `args` to standard output; on failure ends the process (see the module).
pub fn emit(args: std::fmt::Arguments) {
    static CLOSED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    if *CLOSED.get_or_init(stdout_was_closed) {
        exit_on(std::io::Error::from_raw_os_error(EBADF))
    }
    let mut stdout = std::io::stdout().lock();
    if let Err(e) = stdout.write_fmt(args) {
        exit_on(e)
    }
}

/// Linux's "bad file descriptor": what writing to a closed standard output would have given.
const EBADF: i32 = 9;

/// Whether the process started with standard output closed (`>&-`). Rust's runtime then
/// opens /dev/null read-write in its place, so every write would succeed into nothing; a
/// shell's `>/dev/null` opens it write-only. Linux's /proc tells the two apart (elsewhere:
/// never closed).
fn stdout_was_closed() -> bool {
    let target = std::fs::read_link("/proc/self/fd/1");
    let flags = std::fs::read_to_string("/proc/self/fdinfo/1")
        .ok()
        .and_then(|info| {
            let line = info.lines().find(|l| l.starts_with("flags:"))?;
            u32::from_str_radix(line.trim_start_matches("flags:").trim(), 8).ok()
        });
    const ACCESS_MODE: u32 = 0o3;
    const READ_WRITE: u32 = 0o2;
    target.is_ok_and(|t| t == std::path::Path::new("/dev/null"))
        && flags.is_some_and(|f| f & ACCESS_MODE == READ_WRITE)
}

/// Ends the process for a failed write to standard output: quietly with
/// [`BROKEN_PIPE_STATUS`] when the reader has gone, else with the error and status 1.
pub fn exit_on(error: std::io::Error) -> ! {
    if error.kind() == std::io::ErrorKind::BrokenPipe {
        std::process::exit(BROKEN_PIPE_STATUS)
    }
    crate::errln!("error: writing standard output: {error}");
    std::process::exit(1)
}

/// A binary's exit for its command's `result`: success, or the error on standard error as
/// `error: ...` with status 2 where `usage` calls it a usage error (a bad choice on the command
/// line, as clap's own), 1 otherwise.
pub fn exit_code<E: std::fmt::Display>(
    result: Result<(), E>,
    usage: impl FnOnce(&E) -> bool,
) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            crate::errln!("error: {e}");
            std::process::ExitCode::from(if usage(&e) { 2 } else { 1 })
        }
    }
}
