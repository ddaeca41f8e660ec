//! Bad input against a real server (in-process, ephemeral loopback port, a tiny randomly initialised
//! LANet): a matrix of malformed requests, each answered with its gRPC code and a message naming the
//! field, after each of which the server still serves a good scene; a scene that makes the model
//! fail shares a batch with good ones and fails alone; unreadable and over-size messages in a stream
//! and in unary calls; the map store's byte bound. Every wait is bounded.

use std::marker::PhantomData;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use lanet::model::MapEncoding;
use lanet::serve::lanet_backend::{LanetBackend, LanetInput, LoadedModel};
use lanet::serve::pb::predictor_client::PredictorClient;
use lanet::serve::pb::{self, map_element::Kind, scene_request::MapSource};
use lanet::serve::{Backend, BatchOutput, ServeConfig, Server, Work};
use prost::bytes::BufMut;
use prost::Message;

mod common;
use common::recorded::{crop, inline_map as map_of, keep_relations_within, recorded};
use common::serving::{bounded, channel, client, loopback, start_with, tiny_random, LIMIT};
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::codegen::http::uri::PathAndQuery;
use tonic::transport::Channel;
use tonic::{Code, Status};

/// The limits of the matrix server: small, so that scenes at a limit run in milliseconds.
const MAX_AGENTS: usize = 8;
const MAX_ELEMENTS: usize = 48;
const MAX_POINTS: usize = 4000;
const MAX_MESSAGE_MIB: u32 = 2;

fn config() -> ServeConfig {
    ServeConfig {
        max_agents: MAX_AGENTS,
        max_map_elements: MAX_ELEMENTS,
        max_map_points: MAX_POINTS,
        max_message_mib: MAX_MESSAGE_MIB,
        ..loopback()
    }
}

fn loaded() -> LoadedModel {
    tiny_random()
}

async fn start(config: &ServeConfig) -> Server {
    start_with(config, loaded(), |b| b).await
}

// ---------------------------------------------------------------- scenes

/// The smallest recorded scene, cut to the 4 agents observed now nearest its first one and at most
/// 20 map elements near them, plus a crosswalk (so that every map field has an instance).
fn good_scene() -> pb::SceneRequest {
    let smallest = recorded()
        .into_iter()
        .map(|(_, r)| r)
        .min_by_key(|r| r.encoded_len())
        .expect("no recorded scenes");
    let mut out = crop(&smallest, 4);
    out.request_id = "good".into();
    let now = |a: &pb::Agent| a.history.last().filter(|s| !s.missing).map(|s| (s.x, s.y));
    let (cx, cy) = out.agents.iter().find_map(now).unwrap();
    let Some(MapSource::Map(mut map)) = out.map_source.take() else {
        panic!("recordings carry their map inline")
    };
    map.elements.truncate(20);
    keep_relations_within(&mut map);
    let p = |x: f64, y: f64| pb::Point {
        x: cx + x,
        y: cy + y,
        z: 0.0,
    };
    map.elements.push(pb::MapElement {
        id: CROSSWALK_ID,
        points: vec![p(5.0, -3.0), p(5.0, 3.0)],
        kind: Some(Kind::Crosswalk(pb::Crosswalk {
            edge2: vec![p(8.0, -3.0), p(8.0, 3.0)],
        })),
    });
    out.map_source = Some(MapSource::Map(map));
    assert!(out.agents.len() >= 2, "the scene needs two agents");
    out
}

const CROSSWALK_ID: u64 = 9_000_001;

fn map_mut(req: &mut pb::SceneRequest) -> &mut pb::Map {
    match &mut req.map_source {
        Some(MapSource::Map(m)) => m,
        _ => panic!("inline map expected"),
    }
}

fn points(map: &pb::Map) -> usize {
    map.elements
        .iter()
        .map(|e| {
            e.points.len()
                + match &e.kind {
                    Some(Kind::Crosswalk(c)) => c.edge2.len(),
                    _ => 0,
                }
        })
        .sum()
}

/// A straight vehicle lane of `n` points from `(x, y)` eastwards, 0.5 m apart.
fn lane(id: u64, x: f64, y: f64, n: usize) -> pb::MapElement {
    pb::MapElement {
        id,
        points: (0..n)
            .map(|i| pb::Point {
                x: x + 0.5 * i as f64,
                y,
                z: 0.0,
            })
            .collect(),
        kind: Some(Kind::LaneCenterline(pb::LaneCenterline {
            lane_type: pb::LaneType::Vehicle as i32,
            is_intersection: false,
        })),
    }
}

/// The index of the last history state of agent 0 (the current step, observed).
fn now_index(req: &pb::SceneRequest) -> usize {
    req.agents[0].history.len() - 1
}

fn finite_forecasts(r: &pb::SceneResponse) -> bool {
    !r.agents.is_empty()
        && r.agents.iter().all(|a| {
            !a.trajectories.is_empty()
                && a.trajectories.iter().all(|t| {
                    t.probability.is_finite()
                        && !t.x.is_empty()
                        && t.x
                            .iter()
                            .chain(&t.y)
                            .chain(&t.heading)
                            .all(|v| v.is_finite())
                })
        })
}

// ---------------------------------------------------------------- raw messages

/// Sends request bytes as they are (so that a test can send what no encoder would) and decodes
/// responses of type `D`.
struct RawCodec<D>(PhantomData<D>);

impl<D> Default for RawCodec<D> {
    fn default() -> Self {
        RawCodec(PhantomData)
    }
}

struct RawEncoder;

impl Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        dst.put_slice(&item);
        Ok(())
    }
}

struct ProstOnly<D>(PhantomData<D>);

impl<D: Message + Default> Decoder for ProstOnly<D> {
    type Item = D;
    type Error = Status;
    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<D>, Status> {
        D::decode(buf)
            .map(Some)
            .map_err(|e| Status::internal(e.to_string()))
    }
}

impl<D: Message + Default + Send + 'static> Codec for RawCodec<D> {
    type Encode = Vec<u8>;
    type Decode = D;
    type Encoder = RawEncoder;
    type Decoder = ProstOnly<D>;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> ProstOnly<D> {
        ProstOnly(PhantomData)
    }
}

async fn raw_unary<D: Message + Default + Send + Sync + 'static>(
    addr: SocketAddr,
    method: &'static str,
    bytes: Vec<u8>,
) -> Result<D, Status> {
    let mut grpc = tonic::client::Grpc::new(channel(addr).await);
    bounded(grpc.ready()).await.unwrap();
    bounded(grpc.unary(
        tonic::Request::new(bytes),
        PathAndQuery::from_static(method),
        RawCodec::<D>::default(),
    ))
    .await
    .map(|r| r.into_inner())
}

/// Sends `messages` on one `Predict` stream; the responses until the stream ends, and its end.
async fn raw_stream(
    addr: SocketAddr,
    messages: Vec<Vec<u8>>,
) -> (Vec<pb::SceneResponse>, Result<(), Status>) {
    let mut grpc = tonic::client::Grpc::new(channel(addr).await);
    bounded(grpc.ready()).await.unwrap();
    let mut responses = bounded(grpc.streaming(
        tonic::Request::new(tokio_stream::iter(messages)),
        PathAndQuery::from_static("/lanet.v1.Predictor/Predict"),
        RawCodec::<pb::SceneResponse>::default(),
    ))
    .await
    .unwrap()
    .into_inner();
    let mut out = Vec::new();
    loop {
        match bounded(responses.message()).await {
            Ok(Some(r)) => out.push(r),
            Ok(None) => return (out, Ok(())),
            Err(status) => return (out, Err(status)),
        }
    }
}

/// Bytes that do not decode as any message: a varint that never ends.
const GARBAGE: &[u8] = &[
    0x0a, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff,
];

// ---------------------------------------------------------------- the matrix

enum Call {
    One(pb::SceneRequest),
    Put(pb::PutMapRequest),
    /// Raw bytes to `PredictOne`.
    Raw(Vec<u8>),
}

struct Case {
    name: String,
    call: Call,
    /// `Code::Ok`: accepted with finite forecasts.
    code: Code,
    /// What the message must start with (a field path), or contain when it starts with `~`.
    field: String,
}

fn case(name: impl Into<String>, call: Call, code: Code, field: impl Into<String>) -> Case {
    Case {
        name: name.into(),
        call,
        code,
        field: field.into(),
    }
}

fn cases() -> Vec<Case> {
    let good = good_scene();
    let now = now_index(&good);
    let mut out = Vec::new();
    let one = |f: &dyn Fn(&mut pb::SceneRequest)| {
        let mut r = good.clone();
        f(&mut r);
        Call::One(r)
    };
    let invalid = Code::InvalidArgument;

    // Every numeric field of an observed agent state.
    type StateField = fn(&mut pb::AgentState) -> &mut f64;
    let state_fields: [(&str, StateField); 5] = [
        ("x", |s| &mut s.x),
        ("y", |s| &mut s.y),
        ("heading", |s| &mut s.heading),
        ("vx", |s| &mut s.vx),
        ("vy", |s| &mut s.vy),
    ];
    let values = [
        ("NaN", f64::NAN),
        ("+inf", f64::INFINITY),
        ("-inf", f64::NEG_INFINITY),
        ("1e30", 1e30),
        ("3.5e38", 3.5e38),
    ];
    for (name, field) in state_fields {
        for (label, v) in values {
            out.push(case(
                format!("agent state {name} = {label}"),
                one(&|r| *field(&mut r.agents[1].history[now]) = v),
                invalid,
                format!("agents[1].history[{now}].{name}"),
            ));
        }
    }
    // Every numeric field of a map point, and of a crosswalk's second edge.
    type PointField = fn(&mut pb::Point) -> &mut f64;
    let point_fields: [(&str, PointField); 3] = [
        ("x", |p| &mut p.x),
        ("y", |p| &mut p.y),
        ("z", |p| &mut p.z),
    ];
    let crosswalk = map_of(&good)
        .elements
        .iter()
        .position(|e| e.id == CROSSWALK_ID)
        .unwrap();
    for (name, field) in point_fields {
        for (label, v) in [
            ("NaN", f64::NAN),
            ("-inf", f64::NEG_INFINITY),
            ("1e30", 1e30),
        ] {
            out.push(case(
                format!("map point {name} = {label}"),
                one(&|r| *field(&mut map_mut(r).elements[0].points[1]) = v),
                invalid,
                format!("map.elements[0].points[1].{name}"),
            ));
        }
        out.push(case(
            format!("crosswalk edge2 {name} = 3.5e38"),
            one(&|r| {
                if let Some(Kind::Crosswalk(c)) = &mut map_mut(r).elements[crosswalk].kind {
                    *field(&mut c.edge2[0]) = 3.5e38;
                }
            }),
            invalid,
            format!("map.elements[{crosswalk}].crosswalk.edge2[0].{name}"),
        ));
    }
    // Plausibility bounds, each side of the limit.
    let at = format!("agents[1].history[{now}]");
    for (name, v, code) in [
        ("heading = 7 rad (> 2π)", 7.0, invalid),
        ("heading = 180 (degrees)", 180.0, invalid),
        ("heading = -2π", -std::f64::consts::TAU, Code::Ok),
    ] {
        out.push(case(
            name,
            one(&|r| r.agents[1].history[now].heading = v),
            code,
            format!("{at}.heading"),
        ));
    }
    for (name, v, code) in [
        ("vx = 100.5 m/s", 100.5, invalid),
        ("vx = -100 m/s", -100.0, Code::Ok),
    ] {
        out.push(case(
            name,
            one(&|r| r.agents[1].history[now].vx = v),
            code,
            format!("{at}.vx"),
        ));
    }
    out.push(case(
        "vy = 250 m/s (km/h?)",
        one(&|r| r.agents[1].history[now].vy = 250.0),
        invalid,
        format!("{at}.vy"),
    ));
    out.push(case(
        "x = 1e6 + 1 m",
        one(&|r| {
            let s = &mut r.agents[1].history[now];
            s.x = 1.0e6 + 1.0;
        }),
        invalid,
        format!("{at}.x"),
    ));
    out.push(case(
        "NaN in a missing state is ignored",
        one(&|r| {
            let s = &mut r.agents[1].history[0];
            s.missing = true;
            s.x = f64::NAN;
            s.vy = f64::INFINITY;
        }),
        Code::Ok,
        "",
    ));

    // Enum values out of range, and unset.
    for (name, v) in [("99", 99), ("-1", -1), ("0 (unspecified)", 0)] {
        out.push(case(
            format!("agent type {name}"),
            one(&|r| r.agents[0].r#type = v),
            invalid,
            "agents[0].type",
        ));
    }
    out.push(case(
        "agent category 5",
        one(&|r| r.agents[0].category = 5),
        invalid,
        "agents[0].category",
    ));
    let lane0 = map_of(&good)
        .elements
        .iter()
        .position(|e| matches!(e.kind, Some(Kind::LaneCenterline(_))))
        .unwrap();
    for (name, v) in [("0", 0), ("4", 4)] {
        out.push(case(
            format!("lane type {name}"),
            one(&|r| {
                if let Some(Kind::LaneCenterline(c)) = &mut map_mut(r).elements[lane0].kind {
                    c.lane_type = v;
                }
            }),
            invalid,
            format!("map.elements[{lane0}].lane_centerline.lane_type"),
        ));
    }
    out.push(case(
        "mark type 16",
        one(&|r| {
            map_mut(r).elements[0].kind =
                Some(Kind::LaneBoundary(pb::LaneBoundary { mark_type: 16 }))
        }),
        invalid,
        "map.elements[0].lane_boundary.mark_type",
    ));
    out.push(case(
        "element kind unset",
        one(&|r| map_mut(r).elements[0].kind = None),
        invalid,
        "map.elements[0].kind",
    ));
    let relation = map_of(&good).relations.len();
    for (name, v) in [("0", 0), ("42", 42)] {
        out.push(case(
            format!("relation kind {name}"),
            one(&|r| {
                let m = map_mut(r);
                let (a, b) = (m.elements[0].id, m.elements[1].id);
                m.relations.push(pb::Relation {
                    from_id: a,
                    to_id: b,
                    kind: v,
                });
            }),
            invalid,
            format!("map.relations[{relation}].kind"),
        ));
    }

    // Duplicates.
    out.push(case(
        "duplicate agent id",
        one(&|r| r.agents[1].id = r.agents[0].id.clone()),
        invalid,
        "agents[1].id",
    ));
    out.push(case(
        "duplicate element id",
        one(&|r| {
            let m = map_mut(r);
            m.elements[1].id = m.elements[0].id;
        }),
        invalid,
        "map.elements[1].id",
    ));
    out.push(case(
        "duplicate target id",
        one(&|r| r.target_agent_ids = vec![r.agents[0].id.clone(), r.agents[0].id.clone()]),
        invalid,
        "target_agent_ids[1]",
    ));

    // Empty and huge strings.
    let huge = "x".repeat(1_000_000);
    out.push(case(
        "empty agent id",
        one(&|r| r.agents[0].id.clear()),
        invalid,
        "agents[0].id",
    ));
    out.push(case(
        "1 MB duplicate agent id",
        one(&|r| {
            r.agents[0].id = huge.clone();
            r.agents[1].id = huge.clone();
        }),
        invalid,
        "agents[1].id",
    ));
    out.push(case(
        "empty target id",
        one(&|r| r.target_agent_ids = vec![String::new()]),
        invalid,
        "target_agent_ids[0]",
    ));
    out.push(case(
        "1 MB unknown target id",
        one(&|r| r.target_agent_ids = vec![huge.clone()]),
        invalid,
        "target_agent_ids[0]",
    ));
    out.push(case(
        "1 MB request id is echoed in the body",
        one(&|r| r.request_id = huge.clone()),
        Code::Ok,
        "",
    ));
    out.push(case(
        "empty map_id",
        one(&|r| r.map_source = Some(MapSource::MapId(String::new()))),
        invalid,
        "map_id",
    ));
    out.push(case(
        "1 MB map_id",
        one(&|r| r.map_source = Some(MapSource::MapId(huge.clone()))),
        invalid,
        "map_id",
    ));
    out.push(case(
        "unknown map_id",
        one(&|r| r.map_source = Some(MapSource::MapId("ab".repeat(32)))),
        Code::NotFound,
        "map_id",
    ));

    // Missing and empty structure.
    out.push(case(
        "no map source",
        one(&|r| r.map_source = None),
        invalid,
        "map_source",
    ));
    out.push(case(
        "zero-element map",
        one(&|r| *map_mut(r) = pb::Map::default()),
        invalid,
        "map.elements",
    ));
    out.push(case(
        "PutMap without a map",
        Call::Put(pb::PutMapRequest { map: None }),
        invalid,
        "map",
    ));
    out.push(case(
        "PutMap with a zero-element map",
        Call::Put(pb::PutMapRequest {
            map: Some(pb::Map::default()),
        }),
        invalid,
        "map.elements",
    ));
    out.push(case(
        "PutMap with a NaN point",
        Call::Put(pb::PutMapRequest {
            map: Some({
                let mut m = map_of(&good).clone();
                m.elements[2].points[0].y = f64::NAN;
                m
            }),
        }),
        invalid,
        "map.elements[2].points[0].y",
    ));
    out.push(case(
        "one-point polyline",
        one(&|r| map_mut(r).elements[0].points.truncate(1)),
        invalid,
        "map.elements[0].points",
    ));
    out.push(case(
        "one-point crosswalk edge",
        one(&|r| {
            if let Some(Kind::Crosswalk(c)) = &mut map_mut(r).elements[crosswalk].kind {
                c.edge2.truncate(1);
            }
        }),
        invalid,
        format!("map.elements[{crosswalk}].crosswalk.edge2"),
    ));
    out.push(case(
        "no agents",
        one(&|r| r.agents.clear()),
        invalid,
        "agents",
    ));
    out.push(case(
        "nobody observed now",
        one(&|r| {
            for a in &mut r.agents {
                a.history.last_mut().unwrap().missing = true;
            }
        }),
        invalid,
        "agents",
    ));
    out.push(case(
        "empty history",
        one(&|r| r.agents[0].history.clear()),
        invalid,
        "agents[0].history",
    ));
    out.push(case(
        "51 history states",
        one(&|r| {
            let h = &mut r.agents[0].history;
            while h.len() <= 50 {
                h.insert(0, pb::AgentState::default());
            }
        }),
        invalid,
        "agents[0].history",
    ));
    out.push(case(
        "target not observed now",
        one(&|r| {
            r.agents[1].history.last_mut().unwrap().missing = true;
            r.target_agent_ids = vec![r.agents[1].id.clone()];
        }),
        invalid,
        "target_agent_ids[0]",
    ));

    // Limits: at each limit accepted, one over refused.
    let with_agents = |n: usize| {
        one(&|r| {
            let base = r.agents[0].clone();
            let mut i = 0;
            while r.agents.len() < n {
                let mut a = base.clone();
                a.id = format!("extra-{i}");
                for s in &mut a.history {
                    s.y += 2.0 + i as f64;
                }
                r.agents.push(a);
                i += 1;
            }
        })
    };
    out.push(case(
        format!("{MAX_AGENTS} agents (the limit)"),
        with_agents(MAX_AGENTS),
        Code::Ok,
        "",
    ));
    out.push(case(
        format!("{} agents", MAX_AGENTS + 1),
        with_agents(MAX_AGENTS + 1),
        invalid,
        "agents",
    ));
    let (cx, cy) = {
        let s = &good.agents[0].history[now];
        (s.x, s.y)
    };
    let with_elements = |n: usize| {
        one(&|r| {
            let m = map_mut(r);
            let mut id = 8_000_000;
            while m.elements.len() < n {
                m.elements
                    .push(lane(id, cx - 20.0, cy + 0.3 * id as f64 - 2.4e6, 2));
                id += 1;
            }
        })
    };
    out.push(case(
        format!("{MAX_ELEMENTS} map elements (the limit)"),
        with_elements(MAX_ELEMENTS),
        Code::Ok,
        "",
    ));
    out.push(case(
        format!("{} map elements", MAX_ELEMENTS + 1),
        with_elements(MAX_ELEMENTS + 1),
        invalid,
        "map.elements",
    ));
    let with_points = |n: usize| {
        one(&|r| {
            let m = map_mut(r);
            let have = points(m);
            m.elements
                .push(lane(8_500_000, cx - 50.0, cy - 6.0, n - have));
        })
    };
    out.push(case(
        format!("{MAX_POINTS} map points (the limit)"),
        with_points(MAX_POINTS),
        Code::Ok,
        "",
    ));
    out.push(case(
        format!("{} map points", MAX_POINTS + 1),
        with_points(MAX_POINTS + 1),
        invalid,
        "map",
    ));

    // The wire: undecodable and over-size messages.
    out.push(case(
        "undecodable message",
        Call::Raw(GARBAGE.to_vec()),
        invalid,
        "~not a valid protobuf",
    ));
    out.push(case(
        "a message cut short",
        Call::Raw({
            let bytes = good.encode_to_vec();
            bytes[..bytes.len() / 2].to_vec()
        }),
        invalid,
        "~not a valid protobuf",
    ));
    let limit = (MAX_MESSAGE_MIB as usize) << 20;
    out.push(case(
        "a message 1 byte over the size limit",
        Call::Raw({
            let mut r = good.clone();
            r.request_id.clear();
            let base = r.encoded_len();
            // request_id's tag and length prefix take 1 + 3 bytes at this size.
            r.request_id = "x".repeat(limit + 1 - base - 4);
            let bytes = r.encode_to_vec();
            assert_eq!(bytes.len(), limit + 1);
            bytes
        }),
        Code::ResourceExhausted,
        format!("~the limit is: {limit} bytes"),
    ));
    out
}

async fn run_case(
    addr: SocketAddr,
    c: &mut PredictorClient<Channel>,
    call: Call,
) -> Result<(), Status> {
    match call {
        Call::One(req) => {
            let r = bounded(c.predict_one(req)).await?.into_inner();
            if !finite_forecasts(&r) {
                return Err(Status::unknown(format!(
                    "OK without finite forecasts: {r:?}"
                )));
            }
            Ok(())
        }
        Call::Put(req) => bounded(c.put_map(req)).await.map(|_| ()),
        Call::Raw(bytes) => {
            let r: pb::SceneResponse =
                raw_unary(addr, "/lanet.v1.Predictor/PredictOne", bytes).await?;
            if !finite_forecasts(&r) {
                return Err(Status::unknown("OK without finite forecasts"));
            }
            Ok(())
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_input_is_refused_with_its_code_and_field_and_the_server_goes_on() {
    let server = start(&config()).await;
    let addr = server.addr();
    let mut c = client(addr).await;
    let good = good_scene();
    let first = bounded(c.predict_one(good.clone()))
        .await
        .unwrap()
        .into_inner();
    assert!(finite_forecasts(&first));

    let cases = cases();
    assert!(cases.len() >= 60, "{} cases", cases.len());
    let started = Instant::now();
    let mut failures = Vec::new();
    for Case {
        name,
        call,
        code,
        field,
    } in cases
    {
        let result = run_case(addr, &mut c, call).await;
        let verdict = match (&result, code) {
            (Ok(()), Code::Ok) => Ok(()),
            (Ok(()), _) => Err(format!("accepted, expected {code:?}")),
            (Err(s), Code::Ok) => Err(format!("refused: {s:?}")),
            (Err(s), _) => {
                let message = s.message();
                let names = match field.strip_prefix('~') {
                    Some(part) => message.contains(part),
                    None => message.starts_with(&format!("{field}: ")),
                };
                if s.code() != code {
                    Err(format!("{:?} ({message}), expected {code:?}", s.code()))
                } else if !names {
                    Err(format!("message {message:?} does not name {field:?}"))
                } else if message.len() > 512 {
                    Err(format!("a {} byte message", message.len()))
                } else {
                    Ok(())
                }
            }
        };
        let outcome = match &result {
            Ok(()) => "OK".to_string(),
            Err(s) => format!("{:?}: {}", s.code(), s.message()),
        };
        eprintln!("{name:45} → {outcome}");
        if let Err(why) = verdict {
            failures.push(format!("{name}: {why}"));
        }
        // The server still serves.
        match bounded(c.predict_one(good.clone())).await {
            Ok(r) if finite_forecasts(r.get_ref()) => {}
            other => failures.push(format!("after {name}: a good scene got {other:?}")),
        }
    }
    eprintln!("matrix ran in {:?}", started.elapsed());
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    bounded(server.shutdown()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_broken_message_ends_a_stream_with_its_status_after_the_accepted_scenes() {
    let server = start(&config()).await;
    let addr = server.addr();
    let good = good_scene();
    let named = |id: &str| {
        let mut r = good.clone();
        r.request_id = id.into();
        r.encode_to_vec()
    };

    let (responses, end) =
        raw_stream(addr, vec![named("first"), GARBAGE.to_vec(), named("third")]).await;
    assert_eq!(responses.len(), 1, "{responses:?}");
    assert_eq!(responses[0].request_id, "first");
    assert!(finite_forecasts(&responses[0]), "{:?}", responses[0].error);
    let status = end.expect_err("the stream must not end OK");
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().contains("not a valid protobuf"),
        "{status:?}"
    );

    // Several accepted scenes are all answered before the status.
    let limit = (MAX_MESSAGE_MIB as usize) << 20;
    let over = {
        let mut r = good.clone();
        r.request_id = "x".repeat(limit);
        r.encode_to_vec()
    };
    let (responses, end) = raw_stream(
        addr,
        vec![named("a"), named("b"), named("c"), over, named("d")],
    )
    .await;
    let ids: Vec<&str> = responses.iter().map(|r| r.request_id.as_str()).collect();
    assert_eq!(ids, ["a", "b", "c"]);
    assert!(responses.iter().all(finite_forecasts));
    let status = end.expect_err("the stream must not end OK");
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(
        status
            .message()
            .contains(&format!("the limit is: {limit} bytes")),
        "{status:?}"
    );

    // A clean stream still ends OK.
    let (responses, end) = raw_stream(addr, vec![named("only")]).await;
    assert_eq!(responses.len(), 1);
    assert!(end.is_ok(), "{end:?}");
    let text = server.render_metrics();
    assert!(
        text.lines().any(|l| l.starts_with("lanet_requests_total")
            && l.contains("rpc=\"Predict\"")
            && l.contains("INVALID_ARGUMENT")
            && l.ends_with(" 1")),
        "{text}"
    );
    bounded(server.shutdown()).await.unwrap();
}

// ---------------------------------------------------------------- a poisoned scene in a batch

/// Holds every batch at the door while closed (counting arrivals); fails any batch holding an agent
/// named `poison` (standing in for an input that passes validation but that the model cannot
/// handle); records the size of every batch run and whether it held the poison.
#[derive(Clone, Default)]
struct Poisoned {
    /// (closed, batches arrived at the door)
    door: Arc<(Mutex<(bool, usize)>, Condvar)>,
    runs: Arc<Mutex<Vec<(usize, bool)>>>,
}

impl Poisoned {
    fn set_closed(&self, closed: bool) {
        self.door.0.lock().unwrap().0 = closed;
        self.door.1.notify_all();
    }

    fn arrived(&self) -> usize {
        self.door.0.lock().unwrap().1
    }
}

struct PoisonedBackend {
    inner: LanetBackend,
    state: Poisoned,
}

impl Backend for PoisonedBackend {
    type Input = LanetInput;
    type MapEncoding = MapEncoding;
    fn forecast(
        &mut self,
        batch: &[Work<LanetInput, MapEncoding>],
    ) -> anyhow::Result<BatchOutput<MapEncoding>> {
        let (lock, changed) = &*self.state.door;
        let mut door = lock.lock().unwrap();
        door.1 += 1;
        while door.0 {
            door = changed.wait(door).unwrap();
        }
        drop(door);
        let poisoned = batch.iter().any(|w| {
            w.input
                .inputs
                .features
                .agent_ids
                .iter()
                .any(|id| id == "poison")
        });
        self.state
            .runs
            .lock()
            .unwrap()
            .push((batch.len(), poisoned));
        if poisoned {
            anyhow::bail!("poisoned input");
        }
        self.inner.forecast(batch)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scene_the_model_fails_on_fails_alone_in_a_shared_batch() {
    let state = Poisoned::default();
    state.set_closed(true);
    let (prepare, backend, info) = loaded().into_parts();
    let backend = PoisonedBackend {
        inner: backend,
        state: state.clone(),
    };
    let server = Server::start(&config(), prepare, backend, info)
        .await
        .unwrap();
    let addr = server.addr();
    let good = good_scene();
    let spawn = |id: &str, poison: bool| {
        let mut r = good.clone();
        r.request_id = id.into();
        if poison {
            r.agents[1].id = "poison".into();
        }
        tokio::spawn(async move {
            let mut c = client(addr).await;
            bounded(c.predict_one(r)).await
        })
    };
    // The first scene takes the model (held at the door); the next three queue, then batch.
    let holder = spawn("holder", false);
    let deadline = Instant::now() + LIMIT;
    while state.arrived() == 0 {
        assert!(
            Instant::now() < deadline,
            "the first scene never reached the model"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let others = [
        ("good-1", spawn("good-1", false)),
        ("bad", spawn("bad", true)),
        ("good-2", spawn("good-2", false)),
    ];
    let queue_depth = || -> f64 {
        server
            .render_metrics()
            .lines()
            .find_map(|l| {
                l.strip_prefix("lanet_queue_depth ")
                    .map(|v| v.parse().unwrap())
            })
            .unwrap_or(0.0)
    };
    while queue_depth() < 3.0 {
        assert!(Instant::now() < deadline, "the scenes never queued");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    state.set_closed(false);
    assert!(bounded(holder).await.unwrap().is_ok());
    for (name, task) in others {
        let result = bounded(task).await.unwrap();
        if name == "bad" {
            let status = result.unwrap_err();
            assert_eq!(status.code(), Code::Internal, "{status:?}");
            assert!(status.message().contains("poisoned input"), "{status:?}");
        } else {
            match result {
                Ok(r) => assert!(finite_forecasts(r.get_ref()), "{name}"),
                Err(s) => panic!("{name}, batched with a poisoned scene, failed: {s:?}"),
            }
        }
    }
    // The holder alone, the three together (failed), then each of the three alone.
    let runs = state.runs.lock().unwrap().clone();
    assert_eq!(runs[..2], [(1, false), (3, true)], "{runs:?}");
    let mut alone = runs[2..].to_vec();
    alone.sort();
    assert_eq!(alone, [(1, false), (1, false), (1, true)], "{runs:?}");
    bounded(server.shutdown()).await.unwrap();
}

// ---------------------------------------------------------------- the map store's byte bound

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_store_forgets_by_bytes() {
    let server = start(&ServeConfig {
        map_store_mib: 1,
        max_map_points: 200_000,
        ..config()
    })
    .await;
    let mut c = client(server.addr()).await;
    let good = good_scene();
    let (cx, cy) = {
        let s = &good.agents[0].history[now_index(&good)];
        (s.x, s.y)
    };
    // ~0.4 MiB each in memory (16,000 points of 24 bytes): two fit in 1 MiB, three do not.
    let map = |seed: u64| pb::Map {
        elements: (0..16)
            .map(|i| lane(seed * 100 + i, cx - 250.0, cy + i as f64 * 3.0 - 24.0, 1000))
            .collect(),
        relations: Vec::new(),
    };
    let mut ids = Vec::new();
    for seed in 1..=3 {
        let id = bounded(c.put_map(pb::PutMapRequest {
            map: Some(map(seed)),
        }))
        .await
        .unwrap()
        .into_inner()
        .map_id;
        ids.push(id);
    }
    let text = server.render_metrics();
    let gauge = |name: &str| -> f64 {
        text.lines()
            .find_map(|l| l.strip_prefix(&format!("{name} ")))
            .unwrap_or_else(|| panic!("{name} missing:\n{text}"))
            .parse()
            .unwrap()
    };
    let bytes = gauge("lanet_map_store_bytes");
    assert!(
        bytes > 0.7 * (1 << 20) as f64 && bytes <= (1 << 20) as f64,
        "{bytes}"
    );
    assert_eq!(gauge("lanet_map_store_maps"), 2.0);
    let by_id = |id: &str| {
        let mut r = good.clone();
        r.map_source = Some(MapSource::MapId(id.to_string()));
        r
    };
    let status = bounded(c.predict_one(by_id(&ids[0]))).await.unwrap_err();
    assert_eq!(
        status.code(),
        Code::NotFound,
        "the oldest map was forgotten: {status:?}"
    );
    assert!(bounded(c.predict_one(by_id(&ids[2]))).await.is_ok());

    // A map larger than the whole store is refused, naming the flag.
    let big = pb::Map {
        elements: (0..48)
            .map(|i| lane(5000 + i, cx - 250.0, cy + i as f64 * 3.0 - 72.0, 1000))
            .collect(),
        relations: Vec::new(),
    };
    let status = bounded(c.put_map(pb::PutMapRequest { map: Some(big) }))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(
        status.message().starts_with("map: ") && status.message().contains("--map-store-mib"),
        "{status:?}"
    );
    bounded(server.shutdown()).await.unwrap();
}

// ---------------------------------------------------------------- what the size limits cost

/// The densest AV2 fixture tiled (copies 500 m apart, ids renamed) until it holds `agents` agents
/// and `points` map points (at least one copy each).
fn tiled(agents: usize, points: usize) -> lanet::scene::Scene {
    use lanet::scene::av2;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/av2/scenarios/fff0dc7c-2001-4393-a24e-bdbc4eab4fb0");
    let mut base = av2::read_scenario_dir(&dir).unwrap();
    base.validate(&lanet::scene::Limits::default()).unwrap();
    for a in &mut base.agents {
        a.future = None;
    }
    let mut out = base.clone();
    out.agents.clear();
    out.map.elements.clear();
    out.map.relations.clear();
    let mut copy = 0u64;
    while out.agents.len() < agents || out.map.num_points() < points || copy == 0 {
        let dx = 500.0 * copy as f64;
        let shift = |p: &mut lanet::scene::Point| p.x += dx;
        if out.agents.len() < agents {
            for a in &base.agents {
                let mut a = a.clone();
                a.id = format!("{}-{copy}", a.id);
                for s in &mut a.history {
                    if s.observed {
                        s.x += dx;
                    }
                }
                out.agents.push(a);
            }
        }
        if out.map.num_points() < points || copy == 0 {
            let offset = copy * 10_000_000;
            for e in &base.map.elements {
                let mut e = e.clone();
                e.id += offset;
                e.points.iter_mut().for_each(shift);
                if let lanet::scene::ElementKind::Crosswalk { edge2 } = &mut e.kind {
                    edge2.iter_mut().for_each(shift);
                }
                out.map.elements.push(e);
            }
            for r in &base.map.relations {
                let mut r = *r;
                r.from += offset;
                r.to += offset;
                out.map.relations.push(r);
            }
        }
        copy += 1;
    }
    out.agents.truncate(agents.max(1));
    out
}

/// A measurement, not a check of behaviour: what one scene at (and below) the default size limits
/// costs the shipped model, prepare (graph building) and forward, on this machine. Run with
/// `RAYON_NUM_THREADS=2 cargo test --release --test bad_input -- --ignored --nocapture
/// the_size_limits_cost`.
#[test]
#[ignore = "a measurement: seconds to minutes"]
fn the_size_limits_cost() {
    use lanet::serve::Prepare;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/lanet-small");
    let (prepare, mut backend, _) = LoadedModel::load(&dir, "lanet-small", "small")
        .unwrap()
        .into_parts();
    let limits = lanet::scene::Limits::default();
    // (The fixture's map has ~8 points per element: tiling it to the point limit would exceed the
    // element limit first, so the point limit's cost is not measured here.)
    let mut cases = vec![(50, 0), (50, 0), (256, 0), (1024, 0)];
    if let Ok(extra) = std::env::var("LANET_COST_CASES") {
        // e.g. "512:0,128:100000"
        cases = extra
            .split(',')
            .map(|c| {
                let (a, p) = c.split_once(':').unwrap();
                (a.parse().unwrap(), p.parse().unwrap())
            })
            .collect();
    }
    eprintln!("agents  elements  points  prepare_s  forward_s");
    for (agents, points) in cases {
        let mut scene = tiled(agents, points);
        scene.validate(&limits).unwrap();
        let targets: Vec<usize> = (0..scene.agents.len())
            .filter(|&i| scene.agents[i].current().is_some())
            .collect();
        let started = Instant::now();
        let input = prepare.prepare(&scene, &targets).unwrap();
        let prepared = started.elapsed().as_secs_f64();
        let started = Instant::now();
        let out = backend
            .forecast(&[Work {
                input,
                cached_map: None,
            }])
            .unwrap();
        let forward = started.elapsed().as_secs_f64();
        assert_eq!(out.scenes[0].agents.len(), targets.len());
        eprintln!(
            "{:6}  {:8}  {:6}  {prepared:9.3}  {forward:9.3}",
            scene.agents.len(),
            scene.map.elements.len(),
            scene.map.num_points()
        );
    }
}
