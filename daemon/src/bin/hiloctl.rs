//! `hiloctl`: talks to a running `hilod` over its control service.
//!
//! ```sh
//! hiloctl status                         # active model and every counter (--json: as JSON)
//! hiloctl swap wayformer-passive.onnx    # load a model of hilod's --model-dir (or a path)
//! ```

use clap::{Parser, Subcommand};
use hilo_wire::client::{Client, ClientConfig, ClientError};
use hilo_wire::types::{ControlReplyHeader, CounterValue, ErrorCode, Status};
use hilo_wire::{read_str, service};
use std::process::ExitCode;
use std::time::Duration;

/// hiloctl: status and model swaps of a running hilod.
#[derive(Debug, Parser)]
#[command(name = "hiloctl", version, about)]
struct Cli {
    /// Service prefix of the daemon.
    #[arg(
        long,
        env = "HILO_SERVICE_PREFIX",
        default_value = "hilo",
        global = true
    )]
    service_prefix: String,
    /// How long to wait for the answer, s.
    #[arg(long, default_value_t = 30.0, global = true)]
    timeout_s: f64,
    /// What to do.
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the daemon's status: the active model and every counter (sessions, steps, late
    /// responses, fallbacks, the shield, swaps, step times).
    Status {
        /// Print it as one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Swap the motion model: validate, warm up off the serving path, switch between two steps;
    /// on any failure the old model keeps serving and the reason is printed.
    Swap {
        /// A model file in hilod's `--model-dir`, or a path (at most 63 bytes).
        model: String,
    },
}

fn print(h: &ControlReplyHeader) {
    println!("motion model: {}", read_str(&h.motion_model));
    println!("policy: {}", read_str(&h.policy_model));
    println!("{}", read_str(&h.message));
}

fn print_status(h: &ControlReplyHeader, json: bool) {
    let fields = h.counters.fields();
    if json {
        let mut obj = serde_json::Map::new();
        obj.insert("motion_model".into(), read_str(&h.motion_model).into());
        obj.insert("policy".into(), read_str(&h.policy_model).into());
        obj.insert("budget_us".into(), h.budget_us.into());
        for (name, value) in fields {
            let v = match value {
                CounterValue::Count(n) => serde_json::Value::from(n),
                CounterValue::Ms(x) | CounterValue::Fraction(x) => serde_json::Value::from(x),
            };
            obj.insert(name.into(), v);
        }
        println!("{}", serde_json::Value::Object(obj));
        return;
    }
    println!("motion model: {}", read_str(&h.motion_model));
    println!("policy: {}", read_str(&h.policy_model));
    println!("budget: {} µs", h.budget_us);
    for (name, value) in fields {
        println!("{name}: {value}");
    }
}

fn run(cli: &Cli) -> Result<bool, ClientError> {
    let node = service::node(&format!("hiloctl-{}", std::process::id()), false)
        .map_err(|e| ClientError::Ipc(format!("node: {e:?}")))?;
    let client = Client::connect_on(node, &ClientConfig::new(&cli.service_prefix, "hiloctl", 1))?;
    let timeout = Duration::from_secs_f64(cli.timeout_s);
    let reply = match &cli.command {
        Command::Status { .. } => client.status(timeout)?,
        Command::Swap { model } => {
            if model.len() >= hilo_wire::types::NAME_LEN {
                eprintln!(
                    "error: {model:?} is longer than {} bytes: put it in hilod's --model-dir and give its file name",
                    hilo_wire::types::NAME_LEN - 1
                );
                return Ok(false);
            }
            client.swap(model, timeout)?
        }
    };
    let ok = reply.status != Status::Error as u32;
    if ok {
        match &cli.command {
            Command::Status { json } => print_status(&reply, *json),
            Command::Swap { .. } => print(&reply),
        }
    } else {
        eprintln!(
            "refused ({:?}): {}",
            ErrorCode::from_u32(reply.error),
            read_str(&reply.message)
        );
        eprintln!(
            "motion model still serving: {}",
            read_str(&reply.motion_model)
        );
    }
    Ok(ok)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    match run(&cli) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::FAILURE,
        Err(ClientError::Timeout(_)) => {
            eprintln!(
                "error: no answer from hilod on service prefix {:?} within {} s",
                cli.service_prefix, cli.timeout_s
            );
            ExitCode::FAILURE
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
