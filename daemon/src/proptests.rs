//! Properties over arbitrary input: no map upload and no step request panics the daemon's
//! stages, and every bad value is refused naming its field (and its agent).

use crate::expert::{self, CarFollowing};
use crate::planner::rules::RulePolicy;
use crate::planner::situation::{self, Scratch, Situation, Tracks};
use crate::planner::{Command, Planner};
use crate::scene::map::MapIndex;
use crate::scene::neighbors::AgentGrid;
use crate::scene::session::Session;
use hilo_wire::types::{
    AGENT_CONTROLLED, AgentState, ErrorCode, MapElement, ROUTE_LANES, StepHeader,
};
use proptest::prelude::*;
use std::time::Instant;

/// Floats as a peer may send them: ordinary values, extremes and non-finite ones.
fn any_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => -200.0f32..200.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(f32::MAX),
        1 => Just(-0.0f32),
        1 => any::<f32>(),
    ]
}

/// Indices: mostly within a small map, sometimes anything.
fn any_index() -> impl Strategy<Value = u32> {
    prop_oneof![8 => 0u32..8, 1 => Just(u32::MAX), 1 => any::<u32>()]
}

fn any_element() -> impl Strategy<Value = MapElement> {
    (
        0u32..8,
        any_index(),
        any_index(),
        0u32..8,
        any_f32(),
        any_f32(),
        any_f32(),
        proptest::collection::vec(any::<u8>(), 0..40),
    )
        .prop_map(|(kind, index, slot, flags, a, b, c, name)| {
            let mut e = MapElement::point(a, b);
            e.kind = kind;
            e.index = index;
            e.slot = slot;
            e.flags = flags;
            e.c = c;
            let n = name.len().min(e.name.len());
            e.name[..n].copy_from_slice(&name[..n]);
            e
        })
}

fn any_agent() -> impl Strategy<Value = AgentState> {
    (
        (0u64..12, any::<bool>(), any_index(), any_f32(), any_f32()),
        (
            any_f32(),
            any_f32(),
            any_f32(),
            any_f32(),
            any_f32(),
            any_f32(),
        ),
        (any_f32(), 0u32..=(ROUTE_LANES as u32 + 2), any_index()),
    )
        .prop_map(
            |(
                (id, controlled, lane, x, y),
                (heading, speed, accel, yaw_rate, length, width),
                (lane_pos, route_len, route0),
            )| {
                let mut a = AgentState {
                    id,
                    flags: if controlled { AGENT_CONTROLLED } else { 0 },
                    lane,
                    x,
                    y,
                    heading,
                    speed,
                    accel,
                    yaw_rate,
                    length,
                    width,
                    lane_pos,
                    ..AgentState::default()
                };
                a.route_len = route_len;
                a.route[0] = route0;
                a
            },
        )
}

/// The planner stage of one step over the session's agents, as the server runs it: paths,
/// situations, commands and the expert's controls. Returns the controls of the agents served.
fn plan(session: &Session) -> Vec<(f32, f32)> {
    let map = &session.map;
    let agents = &session.agents;
    let mut grid = AgentGrid::default();
    grid.rebuild_from(agents);
    let mut tracks = Tracks::default();
    tracks.build(map, agents, &session.signals, true);
    let scene = situation::Scene {
        map,
        agents,
        tracks: &tracks,
        grid: &grid,
        signals: &session.signals,
    };
    let mut scratch = Scratch::default();
    let situations: Vec<Situation> = (0..agents.len())
        .map(|i| {
            if agents[i].error == ErrorCode::None {
                situation::assess(&scene, i, &mut scratch)
            } else {
                Situation::none()
            }
        })
        .collect();
    let mut commands = vec![Command::none(); agents.len()];
    let _ = Planner::default().plan(
        map,
        agents,
        &situations,
        &grid,
        &mut RulePolicy,
        &mut commands,
    );
    let follow = CarFollowing::default();
    agents
        .iter()
        .enumerate()
        .filter(|(_, a)| a.error == ErrorCode::None && a.controlled)
        .map(|(i, a)| expert::control(map, &a.state, &situations[i], &commands[i], &follow))
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1024))]

    #[test]
    fn any_map_upload_is_built_or_refused_by_record(
        elements in proptest::collection::vec(any_element(), 0..40),
        slots in 0u32..4,
    ) {
        if let Err(e) = MapIndex::build(&elements, slots) {
            prop_assert!(!e.to_string().is_empty());
        }
    }

    #[test]
    fn any_step_is_served_or_refused_by_field_and_agent(
        agents in proptest::collection::vec(any_agent(), 0..12),
        step in any::<u64>(),
        signal_count in 0u32..8,
        signals in proptest::collection::vec(0u8..8, 8),
    ) {
        let map = crate::planner::junction::tests::crossroads(0);
        let lanes = map.len();
        let mut session = Session::new(1, "prop".into(), map, 16, 8, 0.1);
        let mut h = StepHeader { step, agents: agents.len() as u32, signal_count, ..StepHeader::default() };
        h.signals[..8].copy_from_slice(&signals);
        let refusal = session.ingest(&h, &agents, Instant::now());
        if let Some(r) = &refusal {
            prop_assert!(r.code != ErrorCode::None);
            let i = r.agent as usize;
            prop_assert!(i < agents.len(), "{}", r.message);
            prop_assert!(r.message.starts_with(&format!("agent {i} (id {})", agents[i].id)), "{}", r.message);
            prop_assert!(r.message.contains("field `"), "{}", r.message);
        }
        for (a, s) in agents.iter().zip(&session.agents) {
            // A served agent's values are usable: finite, on a lane of the map.
            if s.error == ErrorCode::None {
                prop_assert!(a.x.is_finite() && a.speed.is_finite() && a.heading.is_finite());
                prop_assert!((s.state.lane as usize) < lanes);
            }
        }
        for (acc, steer) in plan(&session) {
            prop_assert!(acc.is_finite() && steer.is_finite(), "control ({acc}, {steer})");
        }
    }
}
