//! The MAVLink bridge with a real ground station (pymavlink, tests/python/ground_station.py):
//! telemetry, parameters through a hot swap, arm / take-off / position target / land, bad
//! input and a command flood, and signing.

use integration_tests::*;

/// A UDP port free on the loopback address now.
fn free_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The messages of the README's ground-station table (its first column).
fn readme_messages() -> Vec<String> {
    let text = std::fs::read_to_string(repo_root().join("README.md")).unwrap();
    let at = text
        .find("### From a ground station (MAVLink)")
        .expect("the README's ground-station section");
    text[at..]
        .lines()
        .skip_while(|l| !l.starts_with("| message |"))
        .skip(2)
        .take_while(|l| l.starts_with('|'))
        .map(|l| {
            l.split('`')
                .nth(1)
                .expect("a message in backticks")
                .to_string()
        })
        .collect()
}

fn counts(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("mavlink.json")).unwrap()).unwrap()
}

/// One flight at a time: two real-time pipelines on two cores would each miss deadlines the
/// other causes, and the ground stations' timeouts with them.
static ONE: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn a_ground_station_flies_the_vehicle_over_mavlink_and_only_signed_commands_get_in_once_signing_is_on(
) {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let flightctl_bin = bin_dir().join("flightctl");

    // signing: a key file, a pipeline that waits on the ground, a ground station without the
    // key, with a wrong one, and with the right one
    let port = free_port();
    let key = scratch("mavlink-key").join("key.hex");
    std::fs::create_dir_all(key.parent().unwrap()).unwrap();
    std::fs::write(&key, "5a".repeat(32)).unwrap();
    let url = format!("udpout:127.0.0.1:{port}");
    let (name, out, mut child) = start_run(
        "mavlink-signed",
        &[
            "--realtime",
            "--commanded",
            "--duration",
            "30",
            "--mavlink",
            &url,
            "--mavlink-signing-key",
            key.to_str().unwrap(),
        ],
    );
    let j = check(
        "ground_station.py",
        &["signing", &port.to_string(), key.to_str().unwrap()],
    );
    assert_eq!(j["signed"], "accepted", "{j}");
    // a bridge that dies is restarted by the supervisor, and the ground station gets it back
    let pid = stage_row(&status(&name).unwrap(), "mavlink").unwrap()["pid"]
        .as_i64()
        .unwrap();
    unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    let t0 = std::time::Instant::now();
    loop {
        let row = status(&name).and_then(|s| stage_row(&s, "mavlink"));
        if row
            .as_ref()
            .is_some_and(|r| r["restarts"] == 1 && r["health"] == "running")
        {
            break;
        }
        assert!(
            t0.elapsed().as_secs() < 20,
            "the bridge was not restarted: {row:?}"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let j = check(
        "ground_station.py",
        &["signing", &port.to_string(), key.to_str().unwrap()],
    );
    assert_eq!(j["signed"], "accepted", "after the restart: {j}");
    flightctl(&["stop", "--pipeline", &name]);
    child.wait().unwrap();
    assert_no_shm(&name);
    let c = counts(&run_dir(&out));
    eprintln!("signing: {}", c["link"]);
    assert!(c["link"]["unsigned"].as_u64().unwrap() >= 1, "{c}");
    assert!(c["link"]["bad_signature"].as_u64().unwrap() >= 1, "{c}");

    // the flight
    let port = free_port();
    let url = format!("udpout:127.0.0.1:{port}");
    let (name, out, mut child) = start_run(
        "mavlink-fly",
        &[
            "--realtime",
            "--commanded",
            "--duration",
            "120",
            "--mavlink",
            &url,
        ],
    );
    let j = check(
        "ground_station.py",
        &[
            "fly",
            &port.to_string(),
            &name,
            flightctl_bin.to_str().unwrap(),
        ],
    );
    eprintln!("ground station: {j}");
    // every message the README says a ground station needs came in
    let listed = readme_messages();
    assert!(listed.len() >= 14, "{listed:?}");
    let got: Vec<&str> = j["messages"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|m| m.as_str())
        .collect();
    for m in &listed {
        assert!(got.contains(&m.as_str()), "{m} never arrived: {got:?}");
    }
    assert!(
        child.wait().unwrap().success(),
        "the run ends after the landing"
    );
    assert_no_shm(&name);
    let dir = run_dir(&out);
    let s = summary(&dir);
    assert_eq!(s["metrics"]["landed"], true, "{}", s["metrics"]);
    assert_eq!(s["metrics"]["collision"], false, "{}", s["metrics"]);
    // the parameter set was a hot swap of the controller with the new value
    let swaps = s["swaps"].as_array().expect("swaps in the summary");
    assert!(
        swaps.iter().any(|w| w["stage"] == "controller"
            && w["sets"]
                .as_array()
                .is_some_and(|a| a.iter().any(|x| x == "hover.tau_velocity=0.8"))),
        "{swaps:?}"
    );
    // the bad input was seen and refused, the flood mostly refused as busy
    let c = counts(&dir);
    eprintln!("mavlink counts: {c}");
    assert!(c["link"]["malformed"].as_u64().unwrap() >= 4, "{c}");
    assert!(c["link"]["foreign"].as_u64().unwrap() >= 1, "{c}");
    assert!(c["targets"].as_u64().unwrap() >= 10, "{c}");
    assert!(
        c["commands"]["MAV_RESULT_UNSUPPORTED"].as_u64().unwrap() >= 500,
        "{c}"
    );
    assert!(c["refused_busy"].as_u64().unwrap() >= 1, "{c}");
}

/// MAVSDK-Python (examples/mavsdk_flight.py) flies the vehicle as its users drive it: health,
/// flight modes, parameters, arm, take-off, go-to, offboard position and velocity, a mission
/// uploaded, downloaded, flown item by item, land; before it, on the ground, pymavlink checks
/// the protocol's corners (PING, message intervals, COMMAND_INT, refusals, an interrupted
/// mission upload that leaves the mission as it was).
#[test]
fn mavsdk_flies_the_vehicle_modes_offboard_and_a_mission() {
    let _one = ONE.lock().unwrap_or_else(|e| e.into_inner());
    let port = free_port();
    let url = format!("udpout:127.0.0.1:{port}");
    let (name, out, mut child) = start_run(
        "mavsdk",
        &[
            "--realtime",
            "--commanded",
            "--duration",
            "240",
            "--mavlink",
            &url,
        ],
    );
    let j = check("ground_station.py", &["protocol", &port.to_string()]);
    eprintln!("protocol: {j}");
    assert_eq!(j["mission_protocol"], "ok", "{j}");
    let mut cmd = std::process::Command::new(python());
    cmd.arg(repo_root().join("examples/mavsdk_flight.py"))
        .arg(port.to_string());
    let o = output_within(&mut cmd, std::time::Duration::from_secs(300), None);
    let stdout = String::from_utf8_lossy(&o.stdout);
    eprintln!("mavsdk: {stdout}");
    assert!(
        o.status.success(),
        "examples/mavsdk_flight.py failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let j: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(j["armable"], true, "{j}");
    assert_eq!(j["downloaded_identical"], true, "{j}");
    assert_eq!(j["landed"], true, "{j}");
    // the modes MAVSDK named on the way, in PX4's layout
    let modes: Vec<&str> = j["modes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|m| m.as_str())
        .collect();
    for m in ["READY", "TAKEOFF", "HOLD", "OFFBOARD", "MISSION", "LAND"] {
        assert!(modes.contains(&m), "{m} never named: {modes:?}");
    }
    // the mission's progress, item by item: 0, 1, 2, 3 and then done (4)
    let seen: Vec<i64> = j["mission_progress"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|x| x.as_i64())
        .collect();
    for k in 0..4 {
        assert!(seen.contains(&k), "item {k} never current: {seen:?}");
    }
    assert!(seen.windows(2).all(|w| w[0] <= w[1]), "{seen:?}");
    assert!(
        child.wait().unwrap().success(),
        "the run ends after the landing"
    );
    assert_no_shm(&name);
    let dir = run_dir(&out);
    let s = summary(&dir);
    assert_eq!(s["metrics"]["landed"], true, "{}", s["metrics"]);
    assert_eq!(s["metrics"]["collision"], false, "{}", s["metrics"]);
    let c = counts(&dir);
    eprintln!("mavlink counts: {c}");
    assert!(c["mission"]["uploads"].as_u64().unwrap() >= 2, "{c}");
    assert!(
        c["mission"]["uploads_timed_out"].as_u64().unwrap() >= 1,
        "{c}"
    );
    assert!(c["pings"].as_u64().unwrap() >= 1, "{c}");
    assert!(c["modes"]["offboard"].as_u64().unwrap() >= 1, "{c}");
}
