use anyhow::Context;
use clap::Parser;
use hilo_daemon::config::Args;
use hilo_daemon::server::Server;

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::new(&args.log))
        .with_target(false)
        // colours only on a terminal: log files stay plain text
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stdout()))
        .init();
    // iceoryx2 warns when it runs without a config file (the defaults are what hilo wants).
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let cfg = args.config().map_err(anyhow::Error::msg)?;
    let mut server = Server::start(cfg).context("hilod could not start")?;
    server.run().context("hilod stopped")?;
    Ok(())
}
