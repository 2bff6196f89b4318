//! In-place request writing over real iceoryx2 shared memory: loan a step request of N agents,
//! write header and agents into the sample, send, and take it on the server side.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use hilo_wire::client::{Client, ClientConfig};
use hilo_wire::service::{self, ServiceNames};
use hilo_wire::types::*;
use std::hint::black_box;

fn request_write(c: &mut Criterion) {
    let prefix = format!("hilo-bench-{}", std::process::id());
    let node = service::node("bench-server", false).unwrap();
    let step = service::step_service(&node, &ServiceNames::new(&prefix)).unwrap();
    let server = step
        .server_builder()
        .initial_max_slice_len(4096)
        .create()
        .unwrap();
    let client = Client::connect(&ClientConfig::new(&prefix, "bench-client", 4096)).unwrap();
    let mut group = c.benchmark_group("step_request_write_and_receive");
    for n in [100usize, 300, 1000, 3000] {
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, &n| {
            let mut step = 0u64;
            b.iter(|| {
                step += 1;
                let pending = client
                    .send_step(n, |h, rows| {
                        h.session = 1;
                        h.step = step;
                        for (i, r) in rows.iter_mut().enumerate() {
                            *r = AgentState {
                                id: i as u64,
                                flags: AGENT_CONTROLLED,
                                lane: 0,
                                x: i as f32,
                                speed: 10.0,
                                ..AgentState::default()
                            };
                        }
                    })
                    .unwrap();
                let req = loop {
                    if let Some(r) = server.receive().unwrap() {
                        break r;
                    }
                };
                black_box(req.payload().len());
                drop(req);
                drop(pending);
            })
        });
    }
    group.finish();
}

criterion_group!(benches, request_write);
criterion_main!(benches);
