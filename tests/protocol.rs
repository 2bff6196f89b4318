//! The wire protocol against a real `hilod` over real shared memory, with a client written only
//! against `hilo-wire`: sessions, steps, and the error replies for bad input.

mod common;

use common::*;
use hilo_wire::client::{Client, ClientConfig, ClientError};
use hilo_wire::types::*;
use std::time::{Duration, Instant};

/// A straight two-lane road with a signalled connection onto a third lane.
fn road() -> Vec<MapElement> {
    vec![
        MapElement::lane(0, "e_0", 13.9, 3.2, 200.0, 0),
        MapElement::point(0.0, 0.0),
        MapElement::point(200.0, 0.0),
        MapElement::successor(2, 0, LINK_PRIORITY),
        MapElement::neighbour(1, NEIGHBOUR_LEFT),
        MapElement::lane(1, "e_1", 13.9, 3.2, 200.0, 0),
        MapElement::point(0.0, 3.2),
        MapElement::point(200.0, 3.2),
        MapElement::neighbour(0, NEIGHBOUR_RIGHT),
        MapElement::lane(2, "f_0", 13.9, 3.2, 100.0, 0),
        MapElement::point(200.0, 0.0),
        MapElement::point(300.0, 0.0),
    ]
}

fn config(max_agents: u32) -> SessionConfig {
    SessionConfig {
        max_agents,
        signal_slots: 1,
        dt: 0.1,
        seed: 1,
        ..SessionConfig::default()
    }
}

fn car(id: u64, x: f32, lane: u32) -> AgentState {
    AgentState {
        id,
        flags: AGENT_CONTROLLED,
        lane,
        x,
        y: if lane == 1 { 3.2 } else { 0.0 },
        speed: 8.0,
        route_len: 1,
        route: [2, NONE_U32, NONE_U32, NONE_U32, NONE_U32, NONE_U32],
        ..AgentState::default()
    }
}

fn step(
    client: &Client,
    session: u64,
    n: u64,
    agents: &[AgentState],
    signal: u8,
) -> Result<(StepReplyHeader, Vec<AgentControl>), ClientError> {
    let pending = client.send_step(agents.len(), |h, out| {
        h.session = session;
        h.step = n;
        h.sim_time = n as f64 * 0.1;
        h.signal_count = 1;
        h.signals[0] = signal;
        for (o, a) in out.iter_mut().zip(agents) {
            *o = *a;
        }
    })?;
    let mut controls = Vec::new();
    let reply = pending.wait(Instant::now() + Duration::from_secs(5), &mut controls)?;
    Ok((reply, controls))
}

#[test]
fn a_session_is_served_and_a_red_light_brakes_the_car_before_it() {
    let p = prefix("served");
    let dir = out_dir("protocol-served");
    let _d = Daemon::start(&p, &[], &dir.join("hilod.log"));
    let client = Client::connect(&ClientConfig::new(&p, "t-served", 8)).unwrap();
    let open = client
        .open(config(8), &road(), Duration::from_secs(5))
        .unwrap();
    assert_eq!(open.max_agents, 8);
    assert_eq!(read_str(&open.motion_model), "expert");
    let agents = [car(1, 170.0, 0), car(2, 20.0, 0)];
    let (reply, controls) = step(&client, open.session, 1, &agents, SIGNAL_RED).unwrap();
    assert_eq!(
        reply.status,
        Status::Ok as u32,
        "{}",
        read_str(&reply.message)
    );
    assert_eq!(reply.step, 1);
    assert_eq!(controls.len(), 2);
    assert_eq!(controls[0].id, 1);
    assert_eq!(reply.from_expert, 2);
    // 30 m before a red stop line at 8 m/s: stop and brake.
    assert_eq!(controls[0].maneuver, Maneuver::Stop as u32);
    assert!(controls[0].accel < -0.5, "accel {}", controls[0].accel);
    // Free road far from the light: speed up towards the limit.
    assert!(controls[1].accel > 0.0, "accel {}", controls[1].accel);
    assert!(reply.times.total_us > 0);
    client.close(open.session, Duration::from_secs(5)).unwrap();
}

#[test]
fn bad_input_gets_errors_naming_field_and_agent_while_another_session_goes_on() {
    let p = prefix("bad");
    let dir = out_dir("protocol-bad");
    let _d = Daemon::start(&p, &[], &dir.join("hilod.log"));
    let good = Client::connect(&ClientConfig::new(&p, "t-good", 8)).unwrap();
    let bad = Client::connect(&ClientConfig::new(&p, "t-bad", 8)).unwrap();
    let gs = good
        .open(config(8), &road(), Duration::from_secs(5))
        .unwrap()
        .session;
    let bs = bad
        .open(config(8), &road(), Duration::from_secs(5))
        .unwrap()
        .session;

    for n in 1..=30u64 {
        // The good session steps normally throughout.
        let (r, c) = step(&good, gs, n, &[car(1, 10.0 + n as f32, 0)], SIGNAL_GREEN).unwrap();
        assert_eq!(
            r.status,
            Status::Ok as u32,
            "good session step {n}: {}",
            read_str(&r.message)
        );
        assert_eq!(c[0].source, Source::Expert as u32);
        match n {
            5 => {
                let mut nan = car(7, 50.0, 0);
                nan.x = f32::NAN;
                let (r, c) = step(&bad, bs, n, &[car(6, 10.0, 0), nan], SIGNAL_GREEN).unwrap();
                let msg = read_str(&r.message);
                assert_eq!(r.status, Status::Partial as u32, "{msg}");
                assert_eq!(r.error, ErrorCode::NotFinite as u32);
                assert_eq!(r.error_agent, 1);
                assert!(msg.contains("`x`") && msg.contains("id 7"), "{msg}");
                assert_eq!(c[1].error, ErrorCode::NotFinite as u32);
                assert_eq!(
                    c[0].error,
                    ErrorCode::None as u32,
                    "the valid agent is still served"
                );
                assert_eq!(c[0].source, Source::Expert as u32);
            }
            10 => {
                let (r, c) = step(&bad, bs, n, &[car(8, 10.0, 99)], SIGNAL_GREEN).unwrap();
                let msg = read_str(&r.message);
                assert_eq!(r.error, ErrorCode::UnknownLane as u32, "{msg}");
                assert!(msg.contains("`lane` = 99") && msg.contains("id 8"), "{msg}");
                assert_eq!(c[0].error, ErrorCode::UnknownLane as u32);
            }
            15 => {
                // A step number that goes backwards is refused whole.
                let (r, _) = step(&bad, bs, 3, &[car(6, 10.0, 0)], SIGNAL_GREEN).unwrap();
                assert_eq!(r.status, Status::Error as u32);
                assert_eq!(r.error, ErrorCode::OutOfOrderStep as u32);
                assert!(read_str(&r.message).contains("`step`"));
            }
            20 => {
                // Too many agents for the session's capacity is refused whole.
                let many: Vec<_> = (0..8).map(|i| car(100 + i, 10.0 * i as f32, 0)).collect();
                let small = Client::connect(&ClientConfig::new(&p, "t-small", 8)).unwrap();
                let ss = small
                    .open(
                        SessionConfig {
                            max_agents: 4,
                            ..config(4)
                        },
                        &road(),
                        Duration::from_secs(5),
                    )
                    .unwrap()
                    .session;
                let (r, _) = step(&small, ss, 1, &many, SIGNAL_GREEN).unwrap();
                assert_eq!(
                    r.error,
                    ErrorCode::TooManyAgents as u32,
                    "{}",
                    read_str(&r.message)
                );
            }
            25 => {
                let (r, _) = step(&bad, 999_999, n, &[car(6, 10.0, 0)], SIGNAL_GREEN).unwrap();
                assert_eq!(r.error, ErrorCode::UnknownSession as u32);
            }
            _ => {}
        }
    }
}

#[test]
fn a_malformed_map_is_refused_with_the_lane_named() {
    let p = prefix("map");
    let dir = out_dir("protocol-map");
    let _d = Daemon::start(&p, &[], &dir.join("hilod.log"));
    let client = Client::connect(&ClientConfig::new(&p, "t-map", 8)).unwrap();
    let mut map = road();
    map[3] = MapElement::successor(42, NONE_U32, 0);
    match client.open(config(8), &map, Duration::from_secs(5)) {
        Err(ClientError::Refused { code, message }) => {
            assert_eq!(code, ErrorCode::BadMap);
            assert!(
                message.contains("e_0") && message.contains("42"),
                "{message}"
            );
        }
        other => panic!(
            "expected a refusal, got {:?}",
            other.map(|r| read_str(&r.message))
        ),
    }
    // The daemon still serves a good open afterwards.
    assert!(
        client
            .open(config(8), &road(), Duration::from_secs(5))
            .is_ok()
    );
}

#[test]
fn a_wrong_layout_version_is_refused() {
    let p = prefix("version");
    let dir = out_dir("protocol-version");
    let _d = Daemon::start(&p, &[], &dir.join("hilod.log"));
    let client = Client::connect(&ClientConfig::new(&p, "t-version", 8)).unwrap();
    let session = client
        .open(config(8), &road(), Duration::from_secs(5))
        .unwrap()
        .session;
    let pending = client
        .send_step(1, |h, out| {
            h.session = session;
            h.step = 1;
            h.layout_version = LAYOUT_VERSION + 7;
            out[0] = car(1, 10.0, 0);
        })
        .unwrap();
    let mut c = Vec::new();
    let r = pending
        .wait(Instant::now() + Duration::from_secs(5), &mut c)
        .unwrap();
    assert_eq!(r.error, ErrorCode::WrongVersion as u32);
    assert!(read_str(&r.message).contains("layout_version"));
}

#[test]
fn agents_the_planner_has_no_time_for_brake_and_are_counted() {
    // A 3 ms budget with the 2 ms guard margin leaves the planner no time at all: every
    // controlled agent goes unassessed, which is what a scene too large for the budget meets.
    let p = prefix("unassessed");
    let dir = out_dir("protocol-unassessed");
    let _d = Daemon::start(&p, &["--budget-ms", "3"], &dir.join("hilod.log"));
    let client = Client::connect(&ClientConfig::new(&p, "t-unassessed", 8)).unwrap();
    let open = client
        .open(config(8), &road(), Duration::from_secs(5))
        .unwrap();
    // Free road at 8 m/s: assessed, the expert would speed up (see the test above).
    let agents = [car(1, 20.0, 0), car(2, 60.0, 1)];
    for n in 1..=3 {
        let (reply, controls) = step(&client, open.session, n, &agents, SIGNAL_GREEN).unwrap();
        assert_eq!(
            reply.status,
            Status::Ok as u32,
            "{}",
            read_str(&reply.message)
        );
        assert_eq!(reply.from_expert, 2);
        for c in &controls {
            assert_eq!(c.source, Source::Expert as u32);
            assert!(
                c.accel <= -2.0,
                "an unassessed agent brakes: accel {}",
                c.accel
            );
            assert!(c.steer.is_finite());
        }
    }
    let counters = client.status(Duration::from_secs(5)).unwrap().counters;
    assert_eq!(counters.unassessed, 6, "{counters:?}");
    client.close(open.session, Duration::from_secs(5)).unwrap();
}

#[test]
fn a_degenerate_lane_is_kept_named_in_the_open_reply_and_its_vehicles_are_driven() {
    let p = prefix("degenerate");
    let dir = out_dir("protocol-degenerate");
    let d = Daemon::start(&p, &[], &dir.join("hilod.log"));
    // e_0 → :j_0_0 (0.1 m, both shape points equal, as SUMO writes some) → f_0
    let mut map = road();
    map[3] = MapElement::successor(3, 0, LINK_PRIORITY);
    map.extend([
        MapElement::lane(3, ":j_0_0", 13.9, 3.2, 0.1, LANE_INTERNAL),
        MapElement::point(200.0, 0.0),
        MapElement::point(200.0, 0.0),
        MapElement::successor(2, NONE_U32, LINK_PRIORITY),
    ]);
    let client = Client::connect(&ClientConfig::new(&p, "t-degenerate", 4)).unwrap();
    let open = client
        .open(config(4), &map, Duration::from_secs(5))
        .unwrap();
    assert_eq!(
        open.status,
        Status::Ok as u32,
        "{}",
        read_str(&open.message)
    );
    let message = read_str(&open.message);
    assert!(message.contains(":j_0_0 (0.10 m)"), "{message}");
    let on_it = AgentState {
        lane: 3,
        x: 200.05,
        route: [2, NONE_U32, NONE_U32, NONE_U32, NONE_U32, NONE_U32],
        ..car(1, 200.05, 3)
    };
    let (reply, controls) = step(&client, open.session, 1, &[on_it], SIGNAL_GREEN).unwrap();
    assert_eq!(
        reply.status,
        Status::Ok as u32,
        "{}",
        read_str(&reply.message)
    );
    assert_eq!(controls[0].error, ErrorCode::None as u32);
    assert_eq!(controls[0].source, Source::Expert as u32);
    assert!(controls[0].accel.is_finite() && controls[0].steer.abs() < 0.1);
    let log = d.log_text();
    assert!(
        log.contains(
            "lane :j_0_0 has 1 distinct centreline point(s): kept as a straight 0.10 m segment"
        ),
        "{log}"
    );
}
