//! `hilo-sumo`: see `hilo-sumo --help`.

use anyhow::Context;
use clap::Parser;
use hilo_bridge::cli::{Cli, Command};
use std::process::ExitCode;
use tracing_subscriber::EnvFilter;

fn main() -> ExitCode {
    if std::env::var_os("PYTHONHOME").is_none()
        && let Some(home) = hilo_bridge::python::build_time_home()
    {
        // SAFETY: first statement of main: no other thread exists that could read the
        // environment at the same time.
        unsafe { std::env::set_var("PYTHONHOME", home) };
    }
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::try_new(&cli.log).unwrap_or_else(|_| EnvFilter::new("info")))
        .with_writer(std::io::stderr)
        .with_target(false)
        // colours only on a terminal: log files stay plain text
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    // iceoryx2 warns about running without a config file; keep its own log for errors.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    match execute(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn execute(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Run(args) => {
            let report = hilo_bridge::run::run(&args)
                .with_context(|| format!("run of {}", args.scenario))?;
            let s = &report.summary;
            println!("{}", s.table());
            if let Some(why) = &s.stopped_early {
                println!("  stopped early: {why}");
            }
            println!(
                "  results in {}/ (summary.json, steps.csv, collisions.csv, sumo/)",
                report.out_dir.display()
            );
        }
        Command::Record(args) => {
            let report = hilo_bridge::run::run(&args.run_args())
                .with_context(|| format!("recording {}", args.scenario))?;
            if let Some(why) = &report.summary.stopped_early {
                println!("  stopped early: {why}");
            }
            let totals = hilo_bridge::record::write_manifest(&args, report.summary.steps)
                .context("writing the dataset manifest")?;
            println!(
                "recorded {} rows in {} scenes ({} shards) from {} steps: {}/manifest.json",
                totals.rows,
                totals.scenes,
                totals.shards,
                report.summary.steps,
                args.out.display()
            );
        }
    }
    Ok(())
}
