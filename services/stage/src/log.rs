//! A minimal stage logger: `<level> <stage>: <message>` on stderr, which the supervisor
//! collects into the run directory. No dependency, no allocation when a level is off.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

/// Log levels, most verbose first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, clap::ValueEnum)]
#[repr(u8)]
pub enum Level {
    Trace = 0,
    Debug = 1,
    Info = 2,
    Warn = 3,
    Error = 4,
}

impl Level {
    fn label(self) -> &'static str {
        match self {
            Level::Trace => "TRACE",
            Level::Debug => "DEBUG",
            Level::Info => "INFO",
            Level::Warn => "WARN",
            Level::Error => "ERROR",
        }
    }
}

static LEVEL: AtomicU8 = AtomicU8::new(Level::Info as u8);
static NAME: OnceLock<String> = OnceLock::new();

/// Sets the process-wide level and the name printed on each line.
pub fn init(name: &str, level: Level) {
    let _ = NAME.set(name.to_string());
    LEVEL.store(level as u8, Ordering::Relaxed);
    // iceoryx2's own log: warnings and errors unless the stage is asked for debug output.
    let iox = match level {
        Level::Trace | Level::Debug => iceoryx2::prelude::LogLevel::Debug,
        Level::Info | Level::Warn => iceoryx2::prelude::LogLevel::Warn,
        Level::Error => iceoryx2::prelude::LogLevel::Error,
    };
    iceoryx2::prelude::set_log_level(iox);
}

/// Whether `level` is printed.
pub fn enabled(level: Level) -> bool {
    level as u8 >= LEVEL.load(Ordering::Relaxed)
}

/// Prints one line if `level` is enabled.
pub fn write(level: Level, args: core::fmt::Arguments<'_>) {
    if enabled(level) {
        let name = NAME.get().map(String::as_str).unwrap_or("stage");
        eprintln!("{} {}: {}", level.label(), name, args);
    }
}

#[macro_export]
macro_rules! info { ($($a:tt)*) => { $crate::log::write($crate::log::Level::Info, format_args!($($a)*)) } }
#[macro_export]
macro_rules! warn { ($($a:tt)*) => { $crate::log::write($crate::log::Level::Warn, format_args!($($a)*)) } }
#[macro_export]
macro_rules! error { ($($a:tt)*) => { $crate::log::write($crate::log::Level::Error, format_args!($($a)*)) } }
#[macro_export]
macro_rules! debug { ($($a:tt)*) => { $crate::log::write($crate::log::Level::Debug, format_args!($($a)*)) } }
