//! The UDP link to one ground station: MAVLink 2 frames out (signed when a key is given),
//! MAVLink 1 and 2 frames in, and the door policy. By default the socket is bound to the
//! loopback address and only the ground station the bridge was pointed at (`udpout:HOST:PORT`,
//! its address and port) is listened to; every other sender is refused and counted unless
//! `--accept-any-sender`. With a signing key, every frame in must carry a valid signature
//! (MAVLink 2 signing: SHA-256 over key, header, payload and a timestamp that must increase);
//! unsigned and wrongly signed frames are refused and counted.

use ::mavlink::dialects::common::{MavCmd, MavMessage, MavResult, COMMAND_ACK_DATA};
use ::mavlink::{MAVLinkMessageRaw, MavHeader, Message as _, SigningConfig, SigningData};
use anyhow::{anyhow, bail, Context, Result};
use serde::Serialize;
use std::net::{IpAddr, Ipv4Addr, SocketAddr, ToSocketAddrs, UdpSocket};
use std::path::Path;

/// The component id of the vehicle's autopilot.
pub const COMPONENT_ID: u8 = 1;

/// What came in and went out, and what was refused.
#[derive(Debug, Default, Clone, Serialize)]
pub struct Counts {
    pub datagrams_in: u64,
    pub frames_in: u64,
    pub frames_out: u64,
    /// Datagrams with no valid frame in them (bad checksums, truncated frames, noise).
    pub malformed: u64,
    /// Frames whose message this dialect does not have, or whose payload does not parse.
    pub unknown: u64,
    /// Those by message id.
    pub unknown_ids: std::collections::BTreeMap<u32, u64>,
    /// Datagrams from another sender than the ground station.
    pub foreign: u64,
    /// Frames without a signature while signing is on.
    pub unsigned: u64,
    /// Frames with a wrong signature (or a replayed timestamp).
    pub bad_signature: u64,
}

/// Who a message goes to: the address and the MAVLink ids of the ground station.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peer {
    pub addr: SocketAddr,
    pub system: u8,
    pub component: u8,
}

/// One message in, with where it came from.
pub struct Incoming {
    pub from: SocketAddr,
    pub header: MavHeader,
    pub message: Payload,
}

impl Incoming {
    /// Its sender, to answer.
    pub fn peer(&self) -> Peer {
        Peer {
            addr: self.from,
            system: self.header.system_id as u8,
            component: self.header.component_id,
        }
    }
}

pub enum Payload {
    Message(MavMessage),
    /// A COMMAND_LONG or COMMAND_INT whose command number the dialect does not have (it is
    /// answered UNSUPPORTED like any command the vehicle does not carry out).
    UnknownCommand {
        command: u16,
        target_system: u8,
        target_component: u8,
    },
}

/// COMMAND_LONG's and COMMAND_INT's message ids, and where their command and target sit in
/// the payload (after seven floats; four floats and three 4-byte numbers).
const COMMAND_LONG_ID: u32 = 76;
const COMMAND_INT_ID: u32 = 75;
const COMMAND_AT: usize = 28;

pub struct Link {
    socket: UdpSocket,
    pub gcs: SocketAddr,
    accept_any: bool,
    signing: Option<SigningData>,
    system_id: u8,
    sequence: u8,
    pub counts: Counts,
    buf: Vec<u8>,
}

/// The ground station's address of `udpout:HOST:PORT`.
pub fn parse_url(url: &str) -> Result<SocketAddr> {
    let rest = url.strip_prefix("udpout:").ok_or_else(|| {
        anyhow!("MAVLink URL `{url}`: expected udpout:HOST:PORT (the ground station's address)")
    })?;
    rest.to_socket_addrs()
        .with_context(|| format!("MAVLink URL `{url}`"))?
        .find(SocketAddr::is_ipv4)
        .ok_or_else(|| anyhow!("MAVLink URL `{url}`: no IPv4 address"))
}

/// A signing key file: 64 hexadecimal digits (32 bytes; e.g. `openssl rand -hex 32`).
pub fn load_key(path: &Path) -> Result<[u8; 32]> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read signing key {}", path.display()))?;
    let hex = text.trim();
    if hex.len() != 64 || !hex.chars().all(|c| c.is_ascii_hexdigit()) {
        bail!(
            "signing key {}: expected 64 hexadecimal digits (32 bytes), got {} characters",
            path.display(),
            hex.len()
        );
    }
    let mut key = [0u8; 32];
    for (i, k) in key.iter_mut().enumerate() {
        *k = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).expect("checked hex");
    }
    Ok(key)
}

impl Link {
    /// Opens the socket on `bind` (default: the loopback address; a ground station elsewhere
    /// needs an explicit one), any port, non-blocking.
    pub fn open(
        gcs: SocketAddr,
        bind: Option<IpAddr>,
        accept_any: bool,
        key: Option<[u8; 32]>,
        system_id: u8,
    ) -> Result<Link> {
        let ip = match bind {
            Some(ip) => ip,
            None if gcs.ip().is_loopback() => IpAddr::V4(Ipv4Addr::LOCALHOST),
            None => bail!(
                "the ground station {gcs} is not on this machine: the bridge binds to the loopback address unless `--bind ADDR` says where (e.g. --bind 0.0.0.0)"
            ),
        };
        let socket = UdpSocket::bind((ip, 0)).with_context(|| format!("cannot bind {ip}"))?;
        socket.set_nonblocking(true)?;
        Ok(Link {
            socket,
            gcs,
            accept_any,
            signing: key.map(|k| SigningData::from_config(SigningConfig::new(k, 0, true, false))),
            system_id,
            sequence: 0,
            counts: Counts::default(),
            buf: vec![0; 65536],
        })
    }

    pub fn local_addr(&self) -> Result<SocketAddr> {
        Ok(self.socket.local_addr()?)
    }

    pub fn signing(&self) -> bool {
        self.signing.is_some()
    }

    /// Every message waiting (never blocks), refused ones counted.
    pub fn receive(&mut self) -> Result<Vec<Incoming>> {
        let mut out = Vec::new();
        loop {
            let (n, from) = match self.socket.recv_from(&mut self.buf) {
                Ok(r) => r,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                // an ICMP port-unreachable of an earlier send (no ground station yet)
                Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => continue,
                Err(e) => return Err(e.into()),
            };
            self.counts.datagrams_in += 1;
            if from != self.gcs && !self.accept_any {
                self.counts.foreign += 1;
                continue;
            }
            let before = out.len();
            let mut frames = 0;
            let mut reader = ::mavlink::MavlinkReader::new(&self.buf[..n]);
            while let Ok(raw) = reader.read_any_raw_message::<MavMessage>() {
                frames += 1;
                if let Some(sig) = &self.signing {
                    match &raw {
                        MAVLinkMessageRaw::V2(r)
                            if r.incompatibility_flags() & ::mavlink::consts::v2::IFLAG_SIGNED
                                != 0 =>
                        {
                            if !sig.verify_signature(r) {
                                self.counts.bad_signature += 1;
                                continue;
                            }
                        }
                        _ => {
                            self.counts.unsigned += 1;
                            continue;
                        }
                    }
                }
                let header = MavHeader {
                    system_id: raw.system_id(),
                    component_id: raw.component_id(),
                    sequence: raw.sequence(),
                };
                match MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) {
                    Ok(m) => out.push(Incoming {
                        from,
                        header,
                        message: Payload::Message(m),
                    }),
                    Err(_)
                        if raw.message_id() == COMMAND_LONG_ID
                            || raw.message_id() == COMMAND_INT_ID =>
                    {
                        // (MAVLink 2 drops trailing zero bytes of a payload)
                        let mut p = [0u8; 33];
                        let n = raw.payload().len().min(33);
                        p[..n].copy_from_slice(&raw.payload()[..n]);
                        out.push(Incoming {
                            from,
                            header,
                            message: Payload::UnknownCommand {
                                command: u16::from_le_bytes([p[COMMAND_AT], p[COMMAND_AT + 1]]),
                                target_system: p[COMMAND_AT + 2],
                                target_component: p[COMMAND_AT + 3],
                            },
                        });
                    }
                    Err(_) => {
                        self.counts.unknown += 1;
                        *self.counts.unknown_ids.entry(raw.message_id()).or_default() += 1;
                    }
                }
            }
            if frames == 0 {
                self.counts.malformed += 1;
            }
            self.counts.frames_in += (out.len() - before) as u64;
        }
        Ok(out)
    }

    /// Sends `m` to the ground station.
    pub fn send(&mut self, m: &MavMessage) {
        let to = self.gcs;
        self.send_to(to, m)
    }

    /// Sends `m` to `to` (the answer to a request goes where the request came from).
    pub fn send_to(&mut self, to: SocketAddr, m: &MavMessage) {
        let header = MavHeader {
            system_id: self.system_id as u32,
            component_id: COMPONENT_ID,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        let mut bytes = Vec::with_capacity(300);
        if ::mavlink::write_v2_msg_signed(&mut bytes, header, m, self.signing.as_ref()).is_ok() {
            // a ground station that is not listening yet: the datagram is lost, as UDP goes
            let _ = self.socket.send_to(&bytes, to);
            self.counts.frames_out += 1;
        }
    }
}

impl Link {
    /// COMMAND_ACK of a command number the dialect has no name for (so no [`MavMessage`] can
    /// carry it): an ACK of another command with its number written in, the checksum and the
    /// signature made again.
    pub fn send_ack_of_number(
        &mut self,
        to: SocketAddr,
        command: u16,
        result: MavResult,
        target: (u8, u8),
    ) {
        use ::mavlink::MessageData;
        let header = MavHeader {
            system_id: self.system_id as u32,
            component_id: COMPONENT_ID,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_NAV_WAYPOINT,
            result,
            target_system: target.0,
            target_component: target.1,
            ..Default::default()
        });
        let mut raw = ::mavlink::MAVLinkV2MessageRaw::new();
        if self.signing.is_some() {
            raw.serialize_message_for_signing(header, &ack);
        } else {
            raw.serialize_message(header, &ack);
        }
        // STX, 9 header bytes, then the payload: the command first (u16), then the result
        let len = raw.payload_length() as usize;
        if len < 3 {
            return; // (a result of 0, ACCEPTED, is never sent this way)
        }
        let b = raw.as_mut_slice();
        b[10..12].copy_from_slice(&command.to_le_bytes());
        let crc = ::mavlink::calculate_crc(&b[1..10 + len], COMMAND_ACK_DATA::EXTRA_CRC);
        b[10 + len..12 + len].copy_from_slice(&crc.to_le_bytes());
        if let Some(sig) = &self.signing {
            sig.sign_message(&mut raw);
        }
        let signature = if self.signing.is_some() { 13 } else { 0 };
        let _ = self
            .socket
            .send_to(&raw.as_slice()[..12 + len + signature], to);
        self.counts.frames_out += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_and_keys_are_checked() {
        assert_eq!(
            parse_url("udpout:127.0.0.1:14550").unwrap(),
            "127.0.0.1:14550".parse().unwrap()
        );
        assert!(
            format!("{:#}", parse_url("udpin:0.0.0.0:14550").unwrap_err())
                .contains("expected udpout:HOST:PORT")
        );
        let far: SocketAddr = "192.0.2.7:14550".parse().unwrap();
        let e = Link::open(far, None, false, None, 1).err().unwrap();
        assert!(format!("{e:#}").contains("--bind"), "{e:#}");
        let dir = std::env::temp_dir().join(format!("quad-key-{}", std::process::id()));
        std::fs::write(&dir, "00ff".repeat(16) + "\n").unwrap();
        assert_eq!(load_key(&dir).unwrap()[..2], [0x00, 0xff]);
        std::fs::write(&dir, "secret").unwrap();
        assert!(format!("{:#}", load_key(&dir).unwrap_err()).contains("64 hexadecimal"));
        std::fs::remove_file(&dir).ok();
    }

    /// Frames between two links: signed ones pass a link with the key, unsigned and wrongly
    /// signed ones are refused and counted, noise is counted as malformed, and a stranger is
    /// not listened to.
    #[test]
    fn the_door_policy_holds() {
        use ::mavlink::dialects::common::*;
        let key = [7u8; 32];
        // the vehicle's link, pointed at a ground station socket
        let gcs = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut vehicle = Link::open(gcs.local_addr().unwrap(), None, false, Some(key), 1).unwrap();
        let to = vehicle.local_addr().unwrap();
        let frame = |signing: Option<&SigningData>| {
            let mut b = Vec::new();
            let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
            let h = MavHeader {
                system_id: 255,
                component_id: 190,
                sequence: 0,
            };
            ::mavlink::write_v2_msg_signed(&mut b, h, &hb, signing).unwrap();
            b
        };
        let good = SigningData::from_config(SigningConfig::new(key, 0, true, false));
        let wrong = SigningData::from_config(SigningConfig::new([8u8; 32], 0, true, false));
        gcs.send_to(&frame(Some(&good)), to).unwrap();
        gcs.send_to(&frame(None), to).unwrap();
        gcs.send_to(&frame(Some(&wrong)), to).unwrap();
        gcs.send_to(b"\xfd\x09 not a frame at all", to).unwrap();
        let stranger = UdpSocket::bind("127.0.0.1:0").unwrap();
        stranger.send_to(&frame(Some(&good)), to).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(50));
        let got = vehicle.receive().unwrap();
        assert_eq!(got.len(), 1);
        let c = &vehicle.counts;
        assert_eq!(
            (c.unsigned, c.bad_signature, c.malformed, c.foreign),
            (1, 1, 1, 1),
            "{c:?}"
        );
        // what the vehicle sends is signed with its key
        vehicle.send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()));
        let mut buf = [0u8; 512];
        gcs.set_read_timeout(Some(std::time::Duration::from_secs(2)))
            .unwrap();
        let n = gcs.recv(&mut buf).unwrap();
        let mut r = ::mavlink::MavlinkReader::new(&buf[..n]);
        match r.read_any_raw_message::<MavMessage>().unwrap() {
            MAVLinkMessageRaw::V2(raw) => {
                let check = SigningData::from_config(SigningConfig::new(key, 0, false, false));
                assert!(check.verify_signature(&raw));
            }
            _ => panic!("a MAVLink 1 frame"),
        }
    }
}
