//! The mission protocol (MISSION_INT, mission type MISSION): a ground station uploads a
//! mission (MISSION_COUNT, then the vehicle asks for each item with MISSION_REQUEST_INT and
//! acknowledges the whole with MISSION_ACK), downloads it (MISSION_REQUEST_LIST), clears it
//! and picks its current item. An upload replaces the mission only once every item is in and
//! flyable: one refused or interrupted halfway (no item for [`TIMEOUT`] after [`RETRIES`]
//! requests) leaves the previous mission as it was. The items become the commander's
//! waypoints ([`plan`]); [`Flying`] follows the commander's progress through them. Pure: time
//! comes in as an argument.

use super::commands::point_int;
pub use super::link::Peer;
use super::ned;
use ::mavlink::dialects::common::*;
use std::time::{Duration, Instant};

/// How long the vehicle waits for an item it asked for before it asks again.
pub const TIMEOUT: Duration = Duration::from_millis(500);
/// How many times it asks for one item before the upload is given up.
pub const RETRIES: u32 = 5;
/// The most items a mission may have.
pub const MAX_ITEMS: u16 = 64;

/// The counts of mavlink.json's `mission`.
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct Counts {
    pub uploads: u64,
    pub uploads_refused: u64,
    pub uploads_timed_out: u64,
    pub downloads: u64,
    pub requests_resent: u64,
}

struct Upload {
    peer: Peer,
    count: u16,
    items: Vec<MISSION_ITEM_INT_DATA>,
    asked: Instant,
    tries: u32,
}

/// The mission and the transfer under way.
#[derive(Default)]
pub struct Missions {
    pub items: Vec<MISSION_ITEM_INT_DATA>,
    pub current: u16,
    upload: Option<Upload>,
    pub counts: Counts,
}

/// A message to `0.addr`.
pub type Out = (Peer, MavMessage);

fn ack(p: Peer, result: MavMissionResult, mission_type: MavMissionType) -> Out {
    (
        p,
        MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: p.system,
            target_component: p.component,
            mavtype: result,
            mission_type,
            ..Default::default()
        }),
    )
}

fn request(p: Peer, seq: u16) -> Out {
    (
        p,
        MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
            target_system: p.system,
            target_component: p.component,
            seq,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        }),
    )
}

impl Missions {
    /// MISSION_COUNT: an upload begins (count 0: the mission is cleared). Geofence and rally
    /// points the vehicle has none of: an empty list is taken, any other refused.
    pub fn count(&mut self, m: &MISSION_COUNT_DATA, from: Peer, now: Instant) -> Vec<Out> {
        if m.mission_type != MavMissionType::MAV_MISSION_TYPE_MISSION {
            let r = if m.count == 0 {
                MavMissionResult::MAV_MISSION_ACCEPTED
            } else {
                MavMissionResult::MAV_MISSION_UNSUPPORTED
            };
            return vec![ack(from, r, m.mission_type)];
        }
        if m.count == 0 {
            self.upload = None;
            self.items.clear();
            self.current = 0;
            self.counts.uploads += 1;
            return vec![ack(
                from,
                MavMissionResult::MAV_MISSION_ACCEPTED,
                m.mission_type,
            )];
        }
        if m.count > MAX_ITEMS {
            self.counts.uploads_refused += 1;
            return vec![ack(
                from,
                MavMissionResult::MAV_MISSION_NO_SPACE,
                m.mission_type,
            )];
        }
        self.upload = Some(Upload {
            peer: from,
            count: m.count,
            items: Vec::new(),
            asked: now,
            tries: 1,
        });
        vec![request(from, 0)]
    }

    /// MISSION_ITEM_INT of an upload: checked by `check` (the item kinds, then the whole
    /// mission when the last is in); the next one asked for, or the mission taken.
    pub fn item(
        &mut self,
        m: &MISSION_ITEM_INT_DATA,
        from: Peer,
        now: Instant,
        check: impl Fn(&[MISSION_ITEM_INT_DATA]) -> Result<(), (MavMissionResult, String)>,
    ) -> (Vec<Out>, Option<String>) {
        let Some(u) = self.upload.as_mut() else {
            return (vec![], None); // no upload under way (a late repeat)
        };
        if u.peer.addr != from.addr || m.seq as usize != u.items.len() {
            return (vec![], None); // out of sequence: the request is repeated on time
        }
        let mut item = m.clone();
        item.current = 0;
        u.items.push(item);
        let verdict = match item_kind(m) {
            Err((r, why)) => Err((r, format!("mission item {}: {why}", m.seq))),
            Ok(_) if u.items.len() == u.count as usize => {
                check(&u.items).map_err(|(r, why)| (r, format!("mission: {why}")))
            }
            Ok(_) => Ok(()),
        };
        if let Err((r, why)) = verdict {
            let peer = u.peer;
            self.upload = None;
            self.counts.uploads_refused += 1;
            return (
                vec![ack(peer, r, MavMissionType::MAV_MISSION_TYPE_MISSION)],
                Some(why),
            );
        }
        if u.items.len() < u.count as usize {
            u.asked = now;
            u.tries = 1;
            return (vec![request(u.peer, u.items.len() as u16)], None);
        }
        let u = self.upload.take().expect("under way");
        self.items = u.items;
        self.current = 0;
        self.counts.uploads += 1;
        (
            vec![ack(
                u.peer,
                MavMissionResult::MAV_MISSION_ACCEPTED,
                MavMissionType::MAV_MISSION_TYPE_MISSION,
            )],
            None,
        )
    }

    /// The upload's timer: the item asked for again, or the upload given up (the previous
    /// mission stays).
    pub fn tick(&mut self, now: Instant) -> (Vec<Out>, Option<String>) {
        let Some(u) = self.upload.as_mut() else {
            return (vec![], None);
        };
        if now.duration_since(u.asked) < TIMEOUT {
            return (vec![], None);
        }
        if u.tries >= RETRIES {
            let (peer, got, count) = (u.peer, u.items.len(), u.count);
            self.upload = None;
            self.counts.uploads_timed_out += 1;
            return (
                vec![ack(
                    peer,
                    MavMissionResult::MAV_MISSION_OPERATION_CANCELLED,
                    MavMissionType::MAV_MISSION_TYPE_MISSION,
                )],
                Some(format!(
                    "mission upload stopped at item {got} of {count}: the previous mission stays"
                )),
            );
        }
        u.tries += 1;
        u.asked = now;
        self.counts.requests_resent += 1;
        (vec![request(u.peer, u.items.len() as u16)], None)
    }

    /// MISSION_REQUEST_LIST: the count (none of the other mission types).
    pub fn list(&mut self, m: &MISSION_REQUEST_LIST_DATA, from: Peer) -> Vec<Out> {
        let count = if m.mission_type == MavMissionType::MAV_MISSION_TYPE_MISSION {
            self.counts.downloads += 1;
            self.items.len() as u16
        } else {
            0
        };
        vec![(
            from,
            MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                target_system: from.system,
                target_component: from.component,
                count,
                mission_type: m.mission_type,
                ..Default::default()
            }),
        )]
    }

    /// MISSION_REQUEST_INT (or the older MISSION_REQUEST) of a download: the item.
    pub fn send_item(&self, seq: u16, mission_type: MavMissionType, from: Peer) -> Vec<Out> {
        match self.items.get(seq as usize) {
            Some(i) if mission_type == MavMissionType::MAV_MISSION_TYPE_MISSION => {
                let mut i = i.clone();
                i.target_system = from.system;
                i.target_component = from.component;
                i.current = (seq == self.current) as u8;
                vec![(from, MavMessage::MISSION_ITEM_INT(i))]
            }
            _ => vec![ack(
                from,
                MavMissionResult::MAV_MISSION_INVALID_SEQUENCE,
                mission_type,
            )],
        }
    }

    /// MISSION_CLEAR_ALL.
    pub fn clear(&mut self, m: &MISSION_CLEAR_ALL_DATA, from: Peer) -> Vec<Out> {
        if m.mission_type == MavMissionType::MAV_MISSION_TYPE_MISSION
            || m.mission_type == MavMissionType::MAV_MISSION_TYPE_ALL
        {
            self.items.clear();
            self.current = 0;
        }
        vec![ack(
            from,
            MavMissionResult::MAV_MISSION_ACCEPTED,
            m.mission_type,
        )]
    }
}

/// What an item is to the vehicle, or why it cannot be flown.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Kind {
    /// Fly there, hold `hold_s`, face `yaw_deg` (MAVLink's heading) if given.
    Waypoint { hold_s: f64, yaw_deg: Option<f64> },
    /// Climb there.
    Takeoff { yaw_deg: Option<f64> },
    /// Fly there at the height flown, then land (the last item).
    Land,
    /// Hold where the previous item ended, this long more.
    Delay { s: f64 },
}

/// The kind of a mission item: NAV_WAYPOINT (param1 hold s, param4 yaw deg), NAV_LOITER_TIME
/// (param1 s), NAV_TAKEOFF (param4 yaw deg), NAV_LAND, NAV_DELAY (param1 s, at no time of
/// day); a position in GLOBAL, GLOBAL_RELATIVE_ALT (or their _INT) or LOCAL_NED. Anything
/// else is refused: MAV_MISSION_UNSUPPORTED, _UNSUPPORTED_FRAME or the bad parameter's.
pub fn item_kind(m: &MISSION_ITEM_INT_DATA) -> Result<Kind, (MavMissionResult, String)> {
    use MavCmd::*;
    use MavMissionResult::*;
    let yaw = |x: f32| x.is_finite().then_some(x as f64);
    let kind = match m.command {
        MAV_CMD_NAV_WAYPOINT | MAV_CMD_NAV_LOITER_TIME => {
            if !(m.param1.is_finite() && m.param1 >= 0.0) {
                return Err((MAV_MISSION_INVALID_PARAM1, "hold time not >= 0 s".into()));
            }
            Kind::Waypoint {
                hold_s: m.param1 as f64,
                yaw_deg: if m.command == MAV_CMD_NAV_WAYPOINT {
                    yaw(m.param4)
                } else {
                    None
                },
            }
        }
        MAV_CMD_NAV_TAKEOFF => Kind::Takeoff {
            yaw_deg: yaw(m.param4),
        },
        MAV_CMD_NAV_LAND => Kind::Land,
        MAV_CMD_NAV_DELAY => {
            if !(m.param1.is_finite() && m.param1 >= 0.0) {
                return Err((MAV_MISSION_INVALID_PARAM1, "delay not >= 0 s".into()));
            }
            if [m.param2, m.param3, m.param4].iter().any(|x| *x >= 0.0) {
                return Err((MAV_MISSION_INVALID_PARAM2, "no delay until a time of day".into()));
            }
            return Ok(Kind::Delay {
                s: m.param1 as f64,
            });
        }
        other => {
            return Err((
                MAV_MISSION_UNSUPPORTED,
                format!("{other:?} not flown (NAV_WAYPOINT, NAV_LOITER_TIME, NAV_TAKEOFF, NAV_LAND, NAV_DELAY)"),
            ))
        }
    };
    if super::commands::frame_place(m.frame).is_none() {
        return Err((
            MAV_MISSION_UNSUPPORTED_FRAME,
            format!("frame {:?} not flown", m.frame),
        ));
    }
    Ok(kind)
}

/// A mission as the commander flies it: its waypoints ([x, y, height, yaw deg, hold s],
/// the stack's frame), the last item each one flies, and the landing at the end, if any.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub waypoints: Vec<[f64; 5]>,
    /// The first item flown.
    pub first: u16,
    /// The last item that each waypoint covers (a delay after a waypoint is part of it).
    pub last_item: Vec<u16>,
    /// The item of the landing that ends it.
    pub land: Option<u16>,
}

/// The commander's waypoints of `items` from item `first`: positions in the stack's frame
/// (an item without a horizontal place at the place before it, `here` at first), headings
/// kept from the item before unless given (`yaw_deg`: the setpoint's, the stack's heading);
/// at most `max` waypoints, each `inside` the flight area.
pub fn plan(
    items: &[MISSION_ITEM_INT_DATA],
    first: u16,
    geo: &ned::Geodetic,
    here: [f64; 3],
    yaw_deg: f64,
    max: usize,
    inside: impl Fn([f64; 3]) -> bool,
) -> Result<Plan, (MavMissionResult, String)> {
    use MavMissionResult::*;
    if first as usize >= items.len() {
        return Err((MAV_MISSION_INVALID_SEQUENCE, format!("no item {first}")));
    }
    let mut p = Plan {
        waypoints: Vec::new(),
        first,
        last_item: Vec::new(),
        land: None,
    };
    let (mut at, mut yaw) = (here, yaw_deg);
    for (i, m) in items.iter().enumerate().skip(first as usize) {
        let seq = i as u16;
        if p.land.is_some() {
            return Err((MAV_MISSION_UNSUPPORTED, "an item after the landing".into()));
        }
        let kind = item_kind(m).map_err(|(r, why)| (r, format!("item {seq}: {why}")))?;
        let heading =
            |y: Option<f64>, was: f64| y.map_or(was, |d| ned::wrap(-d.to_radians()).to_degrees());
        let push = |p: &mut Plan,
                    w: [f64; 3],
                    yaw: f64,
                    hold: f64|
         -> Result<(), (MavMissionResult, String)> {
            if !inside(w) {
                return Err((
                    MAV_MISSION_DENIED,
                    format!(
                        "item {seq} at x {:.2} y {:.2} height {:.2} m: outside the flight area",
                        w[0], w[1], w[2]
                    ),
                ));
            }
            p.waypoints.push([w[0], w[1], w[2], yaw, hold]);
            p.last_item.push(seq);
            Ok(())
        };
        match kind {
            Kind::Delay { s } => match p.waypoints.last_mut() {
                Some(w) => {
                    w[4] += s;
                    *p.last_item.last_mut().expect("one per waypoint") = seq;
                }
                None => push(&mut p, at, yaw, s)?,
            },
            Kind::Waypoint { hold_s, yaw_deg } => {
                at = point_int(m.frame, m.x, m.y, m.z, geo, at).expect("checked frame");
                yaw = heading(yaw_deg, yaw);
                push(&mut p, at, yaw, hold_s)?;
            }
            Kind::Takeoff { yaw_deg } => {
                at = point_int(m.frame, m.x, m.y, m.z, geo, at).expect("checked frame");
                yaw = heading(yaw_deg, yaw);
                push(&mut p, at, yaw, 0.0)?;
            }
            Kind::Land => {
                let to = point_int(m.frame, m.x, m.y, f32::NAN, geo, at).expect("checked frame");
                at = to;
                push(&mut p, at, yaw, 0.0)?;
                p.land = Some(seq);
            }
        }
    }
    if p.waypoints.len() > max {
        return Err((
            MAV_MISSION_NO_SPACE,
            format!("{} waypoints, at most {max}", p.waypoints.len()),
        ));
    }
    Ok(p)
}

/// A mission the commander flies: what has been reported of its progress.
#[derive(Debug, Clone)]
pub struct Flying {
    pub plan: Plan,
    /// Waypoints reported reached.
    done: usize,
    /// The items reported reached (MISSION_ITEM_REACHED), up to this one.
    reached_to: Option<u16>,
    pub landing_sent: bool,
    /// The tick the commander took it: older setpoints still show what it flew before.
    pub from_tick: u64,
    /// Every item reached (the vehicle holds at the last waypoint, or landed).
    pub finished: bool,
}

/// What the commander's progress means for the ground station.
#[derive(Debug, Default, PartialEq)]
pub struct Progress {
    /// Items reached since the last time, in order.
    pub reached: Vec<u16>,
    /// The item flown now (MISSION_CURRENT).
    pub current: u16,
    /// The waypoints are flown and the mission ends in a landing: land now.
    pub land: bool,
}

impl Flying {
    pub fn new(plan: Plan) -> Flying {
        Flying {
            plan,
            done: 0,
            reached_to: None,
            landing_sent: false,
            from_tick: 0,
            finished: false,
        }
    }

    /// Whether the commander's setpoint still flies this mission (no other command replaced
    /// it: as many waypoints, or the landing it ends with).
    pub fn is_flown_by(&self, mission_len: u64, landing: bool) -> bool {
        mission_len == self.plan.waypoints.len() as u64 || (self.landing_sent && landing)
    }

    /// The progress of the commander's waypoint `index` (of the setpoint), `landed`: it
    /// touched down.
    pub fn follow(&mut self, index: u64, landed: bool) -> Progress {
        let n = self.plan.waypoints.len();
        let idx = (index as usize).min(n);
        let mut out = Progress::default();
        let reach_to = |to: u16, out: &mut Progress, r: &mut Option<u16>| {
            let from = r.map_or(self.plan.first, |x| x + 1);
            out.reached.extend(from..=to);
            *r = Some(to);
        };
        while self.done < idx {
            let to = self.plan.last_item[self.done];
            self.done += 1;
            if Some(to) != self.plan.land {
                // (the landing's item is reached on the ground)
                reach_to(to, &mut out, &mut self.reached_to);
            }
        }
        if idx < n {
            out.current = self.reached_to.map_or(self.plan.first, |x| x + 1);
        } else if let Some(l) = self.plan.land {
            out.current = l;
            out.land = !self.landing_sent;
            if landed && self.reached_to != Some(l) {
                reach_to(l, &mut out, &mut self.reached_to);
            }
        } else {
            out.current = self.plan.last_item[n - 1];
        }
        let last = self.plan.land.unwrap_or(self.plan.last_item[n - 1]);
        self.finished = self.reached_to == Some(last);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geo() -> ned::Geodetic {
        ned::Geodetic {
            origin: [47.397742, 8.545594, 488.0],
        }
    }

    #[allow(deprecated)] // MAVSDK sends this frame
    fn wp(seq: u16, north: f64, east: f64, up: f32, hold: f32) -> MISSION_ITEM_INT_DATA {
        let g = geo().of([north, east, 0.0]);
        MISSION_ITEM_INT_DATA {
            seq,
            frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            command: MavCmd::MAV_CMD_NAV_WAYPOINT,
            autocontinue: 1,
            param1: hold,
            param4: f32::NAN,
            x: (g[0] * 1e7).round() as i32,
            y: (g[1] * 1e7).round() as i32,
            z: up,
            ..Default::default()
        }
    }

    fn peer() -> Peer {
        Peer {
            addr: "127.0.0.1:14550".parse().unwrap(),
            system: 255,
            component: 190,
        }
    }

    fn result(o: &[Out]) -> Option<MavMissionResult> {
        o.iter().find_map(|(_, m)| match m {
            MavMessage::MISSION_ACK(a) => Some(a.mavtype),
            _ => None,
        })
    }

    fn upload(m: &mut Missions, items: &[MISSION_ITEM_INT_DATA], t: Instant) -> Vec<Out> {
        let mut out = m.count(
            &MISSION_COUNT_DATA {
                count: items.len() as u16,
                ..Default::default()
            },
            peer(),
            t,
        );
        for i in items {
            out = m.item(i, peer(), t, |_| Ok(())).0;
        }
        out
    }

    #[test]
    fn an_upload_replaces_the_mission_only_when_whole() {
        let t = Instant::now();
        let mut m = Missions::default();
        let first = [wp(0, 0.5, 0.0, 0.8, 1.0), wp(1, 0.5, 0.5, 0.8, 1.0)];
        assert_eq!(
            result(&upload(&mut m, &first, t)),
            Some(MavMissionResult::MAV_MISSION_ACCEPTED)
        );
        assert_eq!(m.items.len(), 2);
        // a second upload stops halfway: requests repeated, then given up; the first stays
        m.count(
            &MISSION_COUNT_DATA {
                count: 3,
                ..Default::default()
            },
            peer(),
            t,
        );
        m.item(&wp(0, 0.1, 0.1, 0.5, 0.0), peer(), t, |_| Ok(()));
        let mut asked = 0;
        let mut gave_up = None;
        for k in 1..20 {
            let (out, note) = m.tick(t + TIMEOUT * k);
            asked += out
                .iter()
                .filter(|(_, x)| matches!(x, MavMessage::MISSION_REQUEST_INT(r) if r.seq == 1))
                .count();
            if note.is_some() {
                gave_up = Some(result(&out));
                break;
            }
        }
        assert_eq!(asked as u32, RETRIES - 1);
        assert_eq!(
            gave_up,
            Some(Some(MavMissionResult::MAV_MISSION_OPERATION_CANCELLED))
        );
        // (param4 is NaN, which equals nothing: the items compared by their place)
        let place = |v: &[MISSION_ITEM_INT_DATA]| {
            v.iter().map(|i| (i.seq, i.x, i.y, i.z)).collect::<Vec<_>>()
        };
        assert_eq!(place(&m.items), place(&first));
        // an unsupported item is refused at once, and the first mission stays
        let mut bad = wp(1, 0.0, 0.0, 0.5, 0.0);
        bad.command = MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH;
        assert_eq!(
            result(&upload(&mut m, &[wp(0, 0.1, 0.1, 0.5, 0.0), bad], t)),
            Some(MavMissionResult::MAV_MISSION_UNSUPPORTED)
        );
        assert_eq!(m.items.len(), 2);
        // download: the items as uploaded
        let out = m.send_item(1, MavMissionType::MAV_MISSION_TYPE_MISSION, peer());
        match &out[0].1 {
            MavMessage::MISSION_ITEM_INT(i) => assert_eq!(i.x, first[1].x),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn items_become_waypoints_and_progress_is_reported_item_by_item() {
        let mut delay = wp(2, 0.0, 0.0, 0.0, 2.0);
        delay.command = MavCmd::MAV_CMD_NAV_DELAY;
        delay.frame = MavFrame::MAV_FRAME_MISSION;
        (delay.param2, delay.param3, delay.param4) = (-1.0, -1.0, -1.0);
        let mut land = wp(3, 0.0, 0.0, 0.0, 0.0);
        land.command = MavCmd::MAV_CMD_NAV_LAND;
        (land.x, land.y) = (0, 0); // no place: where the vehicle is
        let items = [
            wp(0, 0.5, 0.0, 0.8, 0.5),
            wp(1, 0.5, 0.5, 0.8, 0.5),
            delay,
            land,
        ];
        let p = plan(&items, 0, &geo(), [0.0, 0.0, 0.6], 0.0, 16, |_| true).unwrap();
        assert_eq!(p.waypoints.len(), 3);
        // 0.5 m north is the stack's +x; 0.5 m east its -y
        // (to 1e-7 degree: a centimetre)
        assert!((p.waypoints[1][0] - 0.5).abs() < 0.01 && (p.waypoints[1][1] + 0.5).abs() < 0.01);
        assert_eq!(
            p.waypoints[1][4], 2.5,
            "the delay holds at the waypoint before"
        );
        // the landing: where it is (0, 0 keeps the place), at the height flown
        assert_eq!(p.waypoints[2][..3], p.waypoints[1][..3]);
        assert_eq!(p.last_item, vec![0, 2, 3]);
        assert_eq!(p.land, Some(3));
        // outside the flight area: refused
        let e = plan(&items, 0, &geo(), [0.0, 0.0, 0.6], 0.0, 16, |w| w[0] < 0.4).unwrap_err();
        assert_eq!(e.0, MavMissionResult::MAV_MISSION_DENIED);
        let mut f = Flying::new(p);
        assert_eq!(f.follow(0, false).current, 0);
        let g = f.follow(1, false);
        assert_eq!((g.reached, g.current), (vec![0], 1));
        let g = f.follow(2, false);
        assert_eq!((g.reached, g.current, g.land), (vec![1, 2], 3, false));
        let g = f.follow(3, false);
        assert!(g.land && g.reached.is_empty());
        f.landing_sent = true;
        assert!(!f.finished);
        let g = f.follow(3, true);
        assert_eq!((g.reached, g.land), (vec![3], false));
        assert!(f.finished);
        assert!(f.follow(3, true).reached.is_empty());
    }
}
