//! `flightctl topic list | hz | echo` on a flying real-time pipeline: every topic of the table
//! is listed with its type and the running writer, a topic's rate in sim time is its table rate,
//! and echo prints the asked fields decoded; a pipeline that is not running, an unknown topic
//! or field get a clear error and leave no file.

use integration_tests::*;

#[test]
fn a_flying_pipelines_topics_are_listed_measured_and_echoed() {
    let (name, _out, mut flight) =
        start_run("topic", &["--realtime", "--duration", "5", "--no-record"]);
    wait_tick(&name, 1000);
    let list = flightctl(&["topic", "list", "--pipeline", &name]);
    for t in ipc_types::TOPICS {
        let row = list
            .lines()
            .find(|l| l.split_whitespace().next() == Some(t.name))
            .unwrap_or_else(|| panic!("{} not listed:\n{list}", t.name));
        assert!(row.contains((t.type_name)()), "{row}");
    }
    let att = list
        .lines()
        .find(|l| l.starts_with("quad/attitude "))
        .unwrap();
    let cols: Vec<&str> = att.split_whitespace().collect();
    assert_eq!(
        cols[cols.len() - 2],
        "1",
        "one writer of quad/attitude: {att}"
    );
    assert!(att.contains("controller"), "the controller reads it: {att}");

    let hz = flightctl(&[
        "topic",
        "hz",
        "quad/height",
        "--pipeline",
        &name,
        "--for",
        "1",
    ]);
    let sim_hz: f64 = hz
        .split(": ")
        .nth(1)
        .and_then(|s| s.split(" Hz").next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{hz}"));
    assert!(
        (sim_hz - 100.0).abs() < 1.0,
        "quad/height is 100 Hz of sim time: {hz}"
    );

    let echo = flightctl(&[
        "topic",
        "echo",
        "quad/attitude",
        "--pipeline",
        &name,
        "--field",
        "euler",
        "--count",
        "3",
    ]);
    let lines: Vec<&str> = echo.lines().filter(|l| l.starts_with("tick ")).collect();
    assert_eq!(lines.len(), 3, "{echo}");
    for l in &lines {
        assert!(l.contains("euler.0=") && l.contains("euler.2="), "{l}");
        assert!(!l.contains("rates."), "only the asked field: {l}");
    }
    let bad = std::process::Command::new(bin_dir().join("flightctl"))
        .args([
            "topic",
            "echo",
            "quad/attitude",
            "--pipeline",
            &name,
            "--field",
            "nope",
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("no field `nope`"));
    assert!(flight.wait().unwrap().success());
    assert_no_shm(&name);
}

#[test]
fn a_pipeline_that_is_not_running_or_an_unknown_topic_is_a_clear_error() {
    let name = pipeline("topic-none");
    for args in [
        vec!["topic", "list", "--pipeline", &name],
        vec![
            "topic",
            "hz",
            "quad/attitude",
            "--pipeline",
            &name,
            "--for",
            "0.1",
        ],
        vec!["topic", "echo", "quad/nothing", "--pipeline", &name],
    ] {
        let out = std::process::Command::new(bin_dir().join("flightctl"))
            .args(&args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("is it running?") || err.contains("no topic `quad/nothing`"),
            "{args:?}: {err}"
        );
    }
    assert_no_shm(&name);
}
