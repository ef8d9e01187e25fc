use super::*;
use crate::schema::{self, Schema};
use core::mem::{align_of, size_of};

/// Sizes are part of the contract: a change here must come with a new `.vN` in the type name.
#[test]
fn sizes_and_alignment_are_fixed() {
    let expect: &[(&str, usize, usize)] = &[
        (Header::type_name_of(), size_of::<Header>(), 32),
        (RawImu::versioned_name(), size_of::<RawImu>(), 80),
        (Range::versioned_name(), size_of::<Range>(), 48),
        (Flow::versioned_name(), size_of::<Flow>(), 88),
        (Truth::versioned_name(), size_of::<Truth>(), 248),
        (Tachometer::versioned_name(), size_of::<Tachometer>(), 64),
        (Battery::versioned_name(), size_of::<Battery>(), 48),
        (ImuCal::versioned_name(), size_of::<ImuCal>(), 192),
        (AttitudeEst::versioned_name(), size_of::<AttitudeEst>(), 120),
        (HeightEst::versioned_name(), size_of::<HeightEst>(), 184),
        (Setpoint::versioned_name(), size_of::<Setpoint>(), 1024),
        (AttitudeCmd::versioned_name(), size_of::<AttitudeCmd>(), 112),
        (
            ThrustMoments::versioned_name(),
            size_of::<ThrustMoments>(),
            80,
        ),
        (MotorPwm::versioned_name(), size_of::<MotorPwm>(), 160),
        (StageStatus::versioned_name(), size_of::<StageStatus>(), 152),
        (ObserverAck::versioned_name(), size_of::<ObserverAck>(), 40),
        (Command::versioned_name(), size_of::<Command>(), 792),
        (CommandAck::versioned_name(), size_of::<CommandAck>(), 72),
    ];
    for (name, got, want) in expect {
        assert_eq!(got, want, "size of {name}");
    }
    for a in [
        align_of::<RawImu>(),
        align_of::<Truth>(),
        align_of::<MotorPwm>(),
        align_of::<StageStatus>(),
        align_of::<HeightEst>(),
    ] {
        assert_eq!(a, 8);
    }
}

impl Header {
    fn type_name_of() -> &'static str {
        unsafe { <Header as ZeroCopySend>::type_name() }
    }
}

#[test]
fn type_names_carry_versions_and_topics_are_unique() {
    let mut names = std::collections::HashSet::new();
    for t in TOPICS.iter() {
        let tn = (t.type_name)();
        assert!(tn.starts_with("quad."), "{tn}");
        let v = tn.rsplit('.').next().unwrap();
        assert!(
            v.starts_with('v') && v[1..].parse::<u32>().is_ok(),
            "type name {tn} has no layout version"
        );
        assert!(names.insert(t.name), "topic {} twice", t.name);
        assert!(t.max_buffer as u64 > 2 * OBSERVER_WINDOW);
    }
}

#[test]
fn message_topic_binding_matches_table() {
    assert_eq!(RawImu::TOPIC.name, "quad/raw_imu");
    assert_eq!((MotorPwm::TOPIC.type_name)(), MotorPwm::versioned_name());
    assert!(RANGE.due(0) && RANGE.due(10) && !RANGE.due(5));
    assert!(HEIGHT.due(5) && FLOW.due(5));
    // every tick with a range or flow sample is a height tick
    for k in 0..100 {
        assert_eq!(RANGE.due(k) || FLOW.due(k), HEIGHT.due(k));
    }
}

#[test]
fn validation_rejects_nan_inf_and_absurd() {
    let mut m = RawImu::default();
    assert!(m.validate().is_ok());
    m.gyro_dps[1] = f64::NAN;
    let e = m.validate().unwrap_err();
    assert_eq!(e.field, "gyro_dps");
    m.gyro_dps[1] = f64::INFINITY;
    assert!(m.validate().is_err());
    let mut t = ThrustMoments::default();
    t.thrust = 1.0e9;
    assert!(t.validate().is_err());
}

#[test]
fn stage_status_text_round_trip() {
    let mut s = StageStatus::default();
    s.set_text("target/release/quad-stage");
    assert_eq!(s.text(), "target/release/quad-stage");
    assert_eq!(Stage::from_name("mixer"), Some(Stage::Mixer));
    assert_eq!(Stage::Heightflow.name(), "heightflow");
}

#[test]
fn schemas_cover_every_byte_and_name_fields() {
    fn check<T: Message + Schema>() {
        let words: usize = T::FIELDS.iter().map(|f| f.kind.words()).sum();
        assert_eq!(
            words * 8,
            size_of::<T>(),
            "{} schema covers its layout",
            T::ROS_NAME
        );
        assert_eq!(schema::flat_fields::<T>().len(), words);
    }
    check::<RawImu>();
    check::<Range>();
    check::<Flow>();
    check::<Truth>();
    check::<Tachometer>();
    check::<ImuCal>();
    check::<AttitudeEst>();
    check::<HeightEst>();
    check::<Setpoint>();
    check::<AttitudeCmd>();
    check::<ThrustMoments>();
    check::<MotorPwm>();
    check::<StageStatus>();
    check::<ObserverAck>();
    let text = schema::ros2msg::<RawImu>();
    assert!(
        text.starts_with("quad_msgs/Header header\nfloat64[3] gyro_dps\nfloat64[3] accel_g\n"),
        "{text}"
    );
    assert!(
        text.contains("MSG: quad_msgs/Header\nuint64 tick\nuint64 sim_time_ns\n"),
        "{text}"
    );
    assert_eq!(RawImu::ROS_NAME, "quad_msgs/msg/RawImu");
    let flat = schema::flat_fields::<RawImu>();
    assert_eq!(flat[4].0, "gyro_dps.0");
}

#[test]
fn the_message_type_list_is_the_topic_table() {
    macro_rules! names {
        ($($t:path),*) => { vec![$(<$t as Message>::TOPIC.name),*] };
    }
    let listed: Vec<&str> = crate::with_message_types!(names);
    let table: Vec<&str> = TOPICS.iter().map(|t| t.name).collect();
    assert_eq!(listed, table);
}

#[test]
fn stage_numbers_and_names_are_one_list() {
    assert_eq!(Stage::ALL.len(), STAGES.len());
    for (i, st) in Stage::ALL.iter().enumerate() {
        assert_eq!(*st as usize, i, "{st:?}");
        assert_eq!(st.name(), STAGES[i]);
        assert_eq!(Stage::from_name(STAGES[i]), Some(*st));
    }
}

/// The stack table against the topic table: each stage writes exactly the topics whose writer
/// it is, reads only topics of the table written upstream of it, and every topic of the stack
/// has one writer.
#[test]
fn the_stack_table_agrees_with_the_topic_table() {
    let in_table = |t: &TopicSpec| TOPICS.iter().any(|x| std::ptr::eq(*x, t));
    let position = |st: Stage| STACK.iter().position(|s| s.stage == st);
    for (i, s) in STACK.iter().enumerate() {
        if i > 0 {
            assert!(STACK[i - 1].stage < s.stage, "{}: pipeline order", s.name());
        }
        assert!(!s.outputs.is_empty(), "{}: no outputs", s.name());
        for o in s.outputs {
            assert!(in_table(o), "{}: output {} not in TOPICS", s.name(), o.name);
            assert_eq!(o.writer, s.stage, "{}: writes {}", s.name(), o.name);
        }
        // every topic the topic table says it writes, once
        let mut written: Vec<&str> = TOPICS
            .iter()
            .filter(|t| t.writer == s.stage)
            .map(|t| t.name)
            .collect();
        // (and its answers to commands)
        let mut outputs: Vec<&str> = s
            .outputs
            .iter()
            .chain(s.commands.iter().map(|(_, a)| a))
            .map(|t| t.name)
            .collect();
        written.sort();
        outputs.sort();
        assert_eq!(written, outputs, "{}: outputs", s.name());
        let inputs: Vec<&TopicSpec> = [s.primary]
            .into_iter()
            .chain(s.secondary.iter().copied())
            .chain(s.realtime.iter().copied())
            .collect();
        for (k, t) in inputs.iter().enumerate() {
            assert!(in_table(t), "{}: input {} not in TOPICS", s.name(), t.name);
            assert!(t.divider > 0, "{}: input {} has no rate", s.name(), t.name);
            assert!(
                !inputs[..k].iter().any(|x| x.name == t.name),
                "{}: reads {} twice",
                s.name(),
                t.name
            );
            assert!(
                !s.outputs.iter().any(|o| o.name == t.name),
                "{}: reads its own {}",
                s.name(),
                t.name
            );
            // written by the plant, or by a stage before this one
            match position(t.writer) {
                Some(w) => assert!(w < i, "{}: {} from downstream", s.name(), t.name),
                None => assert_eq!(t.writer, Stage::Plant, "{}: {}", s.name(), t.name),
            }
        }
    }
    let topics = stack_topics();
    assert!(topics.iter().any(|t| t.name == BATTERY.name));
    for t in &topics {
        // a stage's outputs and answers; the plant's topics and the supervisor's commands
        let writers = STACK
            .iter()
            .filter(|s| {
                s.outputs
                    .iter()
                    .chain(s.commands.iter().map(|(_, a)| a))
                    .any(|o| o.name == t.name)
            })
            .count()
            + usize::from(position(t.writer).is_none());
        assert_eq!(writers, 1, "{}: {writers} writers", t.name);
    }
    assert_eq!(
        stack_stage(Stage::Mixer).unwrap().state().name,
        MOTOR_PWM.name
    );
    assert!(stack_stage(Stage::Plant).is_none());
    assert_eq!(
        stack_names(),
        "sensors, attitude, heightflow, controller, mixer"
    );
}

/// Only the controller's height is computed beside its consumer (heightflow and the controller
/// both step on the attitude estimate); every other input comes before its primary sample.
#[test]
fn the_height_is_the_only_input_computed_beside_its_consumer() {
    let mut beside = Vec::new();
    for s in STACK.iter() {
        for t in s.secondary.iter().chain(s.realtime) {
            if s.beside(t) {
                beside.push((s.stage, t.name));
            }
        }
    }
    assert_eq!(beside, [(Stage::Controller, HEIGHT.name)]);
}

/// The README's pipeline drawing names every stage and every topic of the stack table, so that
/// it cannot fall behind the table.
#[test]
fn the_readme_drawing_names_every_stage_and_topic_of_the_stack() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md");
    let text = std::fs::read_to_string(path).expect("README.md");
    let section = text
        .split("\n## The pipeline\n")
        .nth(1)
        .expect("a section `## The pipeline`");
    let drawing = section
        .split("```")
        .nth(1)
        .expect("a ``` block in `## The pipeline`");
    // words: topic names (with `/` and `_`) and stage names, split at everything else
    let words: std::collections::HashSet<&str> = drawing
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '/' || c == '_'))
        .filter(|w| !w.is_empty())
        .collect();
    let mut missing: Vec<&str> = STACK
        .iter()
        .map(|s| s.name())
        .chain(stack_topics().iter().map(|t| t.name))
        .filter(|n| !words.contains(n))
        .collect();
    missing.dedup();
    assert!(
        missing.is_empty(),
        "README.md's pipeline drawing lacks {missing:?}"
    );
}
