//! `evrecon`: event-camera recordings to 3D. This binary only parses flags, opens the inputs,
//! draws progress and picks exit codes; the work lives in the `evrecon` library (the pipeline,
//! evaluation, training: `app/src/lib.rs`) and in evrecon-core / -recon / -export / -model.

mod batch;
mod cli;
mod device;
mod eval;
mod frames;
mod inspect;
mod model_cmd;
mod output;
mod progress;
mod reconstruct;
mod simulate;
mod train;

use std::process::ExitCode;

use clap::Parser;

use cli::{Cli, Command};

/// Exit code for bad input or usage (unreadable/invalid files, wrong flags).
const EXIT_BAD_INPUT: u8 = 2;
/// Exit code for internal failures (bugs, disk full, ...).
const EXIT_INTERNAL: u8 = 1;

pub use evrecon::{UserError, user_error};

/// Keeps glibc from returning every large freed tensor buffer to the OS: candle allocates a
/// fresh buffer per op, and a buffer that glibc maps and unmaps costs page faults on every
/// use (a third of a training step's time went to the kernel; VGGT-1B bf16 runs ~20 %
/// faster without them). No buffer is mmap'd on its own (glibc caps M_MMAP_THRESHOLD at
/// 32 MiB, below VGGT-1B's activations, so the threshold alone is not enough) and the heap's
/// top is never trimmed: freed memory is reused, and the heap stays at its peak.
fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

/// Candle 0.11's pool threads spin 25,000 times after each op before they sleep, on the cores
/// rayon's threads (our kernels, gemm) work on. In the training step that was ~20 % more CPU
/// time at the same wall time (user 19.5-23.5 s against 15.8-17.6 s over the train bench's
/// 14 s; `reconstruct samples/street` level, 3.24-3.49 s against 3.18-3.35 s): CPU that
/// work beside it (a second run, a build) lost. The user's own setting wins.
fn quiet_candle_pool() {
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        // SAFETY: called first in main, before any other thread exists, so nothing reads the
        // environment concurrently.
        unsafe { std::env::set_var("CANDLE_BARRIER_POOL_SPIN_LIMIT", "0") };
    }
}

fn main() -> ExitCode {
    quiet_candle_pool();
    tune_allocator();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { ExitCode::from(EXIT_BAD_INPUT) } else { ExitCode::SUCCESS };
        }
    };
    init_logging(cli.quiet, cli.verbose);
    output::install_stop_handler();
    match try_main(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("evrecon: error: {}", chain(&err));
            ExitCode::from(exit_code(&err))
        }
    }
}

fn try_main(cli: Cli) -> anyhow::Result<()> {
    let quiet = cli.quiet;
    match cli.command {
        Command::Inspect(args) => inspect::inspect(args, quiet),
        Command::Frames(args) => frames::frames(args, quiet),
        Command::Model(cmd) => model_cmd::model(cmd, quiet),
        Command::Simulate(args) => simulate::simulate(args, quiet),
        Command::Reconstruct(args) => reconstruct::reconstruct(*args, quiet),
        Command::Eval(args) => eval::eval(args),
        Command::Batch(args) => batch::batch(args, quiet),
        Command::TrainTeacher(args) => train::train_teacher(args, quiet),
        Command::Distill(args) => train::distill(args, quiet),
    }
}

/// The exit code of a failed run: 2 where the error says it is the user's to fix
/// ([`evrecon::error::is_user_error`]), else internal.
fn exit_code(err: &anyhow::Error) -> u8 {
    if evrecon::error::is_user_error(err) { EXIT_BAD_INPUT } else { EXIT_INTERNAL }
}

fn chain(err: &anyhow::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    for cause in err.chain() {
        let s = cause.to_string();
        if !parts.iter().any(|p| p.contains(&s)) {
            parts.push(s);
        }
    }
    parts.join(": ")
}

fn init_logging(quiet: bool, verbose: u8) {
    let default = if quiet {
        "error"
    } else {
        match verbose {
            0 => "warn",
            1 => "info",
            _ => "debug",
        }
    };
    let filter = tracing_subscriber::EnvFilter::try_from_env("EVRECON_LOG").unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_target(false).init();
}
