//! The messages for Python: every message of [`crate::TOPICS`] as a `ctypes.Structure`
//! generated from its schema (`flightctl schema --python` writes python/quadstack/messages.py),
//! and the Rust layout (size, alignment, field offsets, type name) as JSON
//! (`flightctl schema --layout`), which the layout test compares with what ctypes makes of the
//! generated classes. iceoryx2's Python bindings take such a class as a payload type: its
//! `type_name()` is the one iceoryx2 checks when a service is opened, so a class of another
//! layout version is refused by name.

use crate::schema::{Field, FieldKind, Schema};
use crate::Message;

/// One message: its class name, versioned type name, topic and Rust layout.
#[derive(Debug, Clone)]
pub struct Entry {
    pub class: &'static str,
    pub type_name: &'static str,
    pub topic: &'static str,
    /// Published every `divider` ticks; 0: event-driven.
    pub divider: u64,
    pub size: usize,
    pub align: usize,
    pub fields: &'static [Field],
    pub offsets: &'static [usize],
    /// What its consumers check ([`Message::LIMITS`]).
    pub limits: &'static [crate::Limit],
}

fn class_of(ros_name: &'static str) -> &'static str {
    ros_name.rsplit('/').next().unwrap_or(ros_name)
}

fn entry<T: Message + Schema>() -> Entry {
    Entry {
        class: class_of(T::ROS_NAME),
        type_name: T::versioned_name(),
        topic: T::TOPIC.name,
        divider: T::TOPIC.divider,
        size: core::mem::size_of::<T>(),
        align: core::mem::align_of::<T>(),
        fields: T::FIELDS,
        offsets: T::OFFSETS,
        limits: T::LIMITS,
    }
}

/// Every message, in the order of [`crate::with_message_types`].
pub fn entries() -> Vec<Entry> {
    macro_rules! each {
        ($($t:ty),* $(,)?) => { vec![$(entry::<$t>()),*] };
    }
    crate::with_message_types!(each)
}

fn ctype(kind: &FieldKind) -> String {
    match kind {
        FieldKind::F64 => "ctypes.c_double".into(),
        FieldKind::U64 => "ctypes.c_uint64".into(),
        FieldKind::I64 => "ctypes.c_int64".into(),
        FieldKind::F64Array(n) => format!("ctypes.c_double * {n}"),
        FieldKind::U64Array(n) => format!("ctypes.c_uint64 * {n}"),
        FieldKind::I64Array(n) => format!("ctypes.c_int64 * {n}"),
        FieldKind::Nested(name, _) => class_of(name).into(),
    }
}

fn class(out: &mut String, name: &str, doc: &str, fields: &[Field], type_name: Option<&str>) {
    out.push_str(&format!(
        "\n\nclass {name}(ctypes.Structure):\n    \"\"\"{doc}\"\"\"\n\n    _fields_ = [\n"
    ));
    for f in fields {
        out.push_str(&format!("        (\"{}\", {}),\n", f.name, ctype(&f.kind)));
    }
    out.push_str("    ]\n");
    if let Some(t) = type_name {
        out.push_str(&format!(
            "\n    @staticmethod\n    def type_name() -> str:\n        return \"{t}\"\n"
        ));
    }
}

fn rate(divider: u64) -> String {
    match divider {
        0 => "event-driven".into(),
        1 => format!("every tick, {} Hz", crate::BASE_RATE_HZ),
        d => format!(
            "every {d} ticks, {} Hz",
            crate::BASE_RATE_HZ as f64 / d as f64
        ),
    }
}

/// The Python module: one `ctypes.Structure` per message (nested types first), `TOPICS` (topic
/// name → class) and `LAYOUT_VERSION`.
pub fn module() -> String {
    let entries = entries();
    let mut out = String::from(
        "\"\"\"The flight stack's messages as ctypes structures.\n\n\
         Generated from ipc-types by `flightctl schema --python`; do not edit (a test compares this\n\
         file with the generator's output and each class with the Rust layout).\n\"\"\"\n\n\
         import ctypes\n",
    );
    out.push_str(&format!("\nLAYOUT_VERSION = {}\n", crate::LAYOUT_VERSION));
    // nested types, each once, before their first use
    let mut nested: Vec<(&'static str, &'static [Field])> = Vec::new();
    fn collect(fields: &'static [Field], nested: &mut Vec<(&'static str, &'static [Field])>) {
        for f in fields {
            if let FieldKind::Nested(name, inner) = f.kind {
                collect(inner, nested);
                if !nested.iter().any(|(n, _)| *n == name) {
                    nested.push((name, inner));
                }
            }
        }
    }
    for e in &entries {
        collect(e.fields, &mut nested);
    }
    for (name, fields) in &nested {
        class(
            &mut out,
            class_of(name),
            &format!("{name} (nested in the messages)."),
            fields,
            None,
        );
    }
    for e in &entries {
        class(
            &mut out,
            e.class,
            &format!("{} on `{}` ({}).", e.type_name, e.topic, rate(e.divider)),
            e.fields,
            Some(e.type_name),
        );
    }
    out.push_str("\n\n# topic name -> payload class\nTOPICS = {\n");
    for e in &entries {
        out.push_str(&format!("    \"{}\": {},\n", e.topic, e.class));
    }
    out.push_str("}\n");
    protocol(&mut out);
    limits(&mut out, &entries);
    out
}

/// The messages' validation ([`Message::validate`]) from the same bounds: `LIMITS` and
/// `validate(msg)`.
fn limits(out: &mut String, entries: &[Entry]) {
    out.push_str(
        "\n# topic name -> what its consumers check (ipc-types' Message::LIMITS): (field, label,\n\
         #   limit), every value of the field finite with |v| <= limit\nLIMITS = {\n",
    );
    for e in entries {
        let l: Vec<String> = e
            .limits
            .iter()
            .map(|l| format!("(\"{}\", \"{}\", {:?})", l.field, l.label, l.limit))
            .collect();
        out.push_str(&format!("    \"{}\": [{}],\n", e.topic, l.join(", ")));
    }
    out.push_str(
        "}\n_LIMITS_OF = {TOPICS[t]: v for t, v in LIMITS.items()}\n\n\n\
         def validate(msg):\n    \
         \"\"\"None when `msg` is valid (Message::validate), else the label and value of the first\n    \
         value that is NaN, infinite or beyond its limit.\"\"\"\n    \
         for field, label, limit in _LIMITS_OF[type(msg)]:\n        \
         v = getattr(msg, field)\n        \
         for x in (v,) if isinstance(v, float) else v:\n            \
         if not abs(x) <= limit:  # (NaN compares false)\n                \
         return label, x\n    \
         return None\n",
    );
}

/// What a stage needs of the runtime's protocol besides the messages: the tick, the stage
/// numbers, the lifecycle events, each topic's rate and QoS (a service opened with other
/// settings is refused) and the stack's stage graph.
fn protocol(out: &mut String) {
    use crate::topics::*;
    out.push_str(&format!(
        "\n# the base rate and the stage protocol's constants\nBASE_RATE_HZ = {}\nTICK_S = {:?}\n\
         HEARTBEAT_TICKS = {HEARTBEAT_TICKS}\nRESUME_HISTORY = {RESUME_HISTORY}\n",
        crate::BASE_RATE_HZ,
        crate::TICK_S
    ));
    out.push_str("\n# stage name -> number (StageStatus.stage)\nSTAGES = {\n");
    for st in Stage::ALL {
        out.push_str(&format!("    \"{}\": {},\n", st.name(), st as u64));
    }
    out.push_str("}\n\n# lifecycle event name -> number (StageStatus.event)\nLIFECYCLE = {\n");
    for (i, n) in crate::lifecycle::NAMES.iter().enumerate() {
        out.push_str(&format!("    \"{n}\": {i},\n"));
    }
    out.push_str(
        "}\n\n# topic name -> (divider: published on ticks k % divider == 0, 0: event-driven,\n\
         #   history, max_buffer, max_publishers, max_subscribers, max_nodes)\nQOS = {\n",
    );
    for t in crate::TOPICS.iter() {
        out.push_str(&format!(
            "    \"{}\": ({}, {}, {}, {}, {}, {}),\n",
            t.name,
            t.divider,
            t.history,
            t.max_buffer,
            t.max_publishers,
            t.max_subscribers,
            t.max_nodes
        ));
    }
    out.push_str(
        "}\n\n# the stack's stages: the input each steps on, the inputs joined by tick, the\n\
         # inputs read as they come in real time, the outputs (the first is its state), and the\n\
         # commands it takes and answers (topics), if any\nSTACK = {\n",
    );
    let names = |v: &[&TopicSpec]| {
        v.iter()
            .map(|t| format!("\"{}\"", t.name))
            .collect::<Vec<_>>()
            .join(", ")
    };
    for s in STACK.iter() {
        let commands = match s.commands {
            Some((c, a)) => format!("[\"{}\", \"{}\"]", c.name, a.name),
            None => "None".into(),
        };
        out.push_str(&format!(
            "    \"{}\": {{\"primary\": \"{}\", \"secondary\": [{}], \"realtime\": [{}], \"outputs\": [{}], \"commands\": {commands}}},\n",
            s.name(),
            s.primary.name,
            names(s.secondary),
            names(s.realtime),
            names(s.outputs)
        ));
    }
    out.push_str("}\n");
}

/// The Rust layout of every message as JSON: `{"layout_version": N, "messages": [{"class",
/// "type_name", "topic", "size", "align", "fields": [{"name", "offset"}]}]}`.
pub fn layout_json() -> String {
    let msgs: Vec<String> = entries()
        .iter()
        .map(|e| {
            let fields: Vec<String> = e
                .fields
                .iter()
                .zip(e.offsets)
                .map(|(f, o)| format!("{{\"name\": \"{}\", \"offset\": {o}}}", f.name))
                .collect();
            format!(
                "{{\"class\": \"{}\", \"type_name\": \"{}\", \"topic\": \"{}\", \"size\": {}, \"align\": {}, \"fields\": [{}]}}",
                e.class,
                e.type_name,
                e.topic,
                e.size,
                e.align,
                fields.join(", ")
            )
        })
        .collect();
    format!(
        "{{\"layout_version\": {}, \"messages\": [\n  {}\n]}}\n",
        crate::LAYOUT_VERSION,
        msgs.join(",\n  ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_message_is_generated_with_the_offsets_its_words_give() {
        let e = entries();
        assert_eq!(e.len(), crate::TOPICS.len(), "one class per topic");
        for m in &e {
            // ctypes lays out 8-byte fields back to back, as the words of the schema say
            let mut at = 0;
            for (f, o) in m.fields.iter().zip(m.offsets) {
                assert_eq!(*o, at, "{}.{}", m.class, f.name);
                at += 8 * f.kind.words();
            }
            assert_eq!(at, m.size, "{}", m.class);
            assert_eq!(m.align, 8, "{}", m.class);
        }
        let py = module();
        for m in &e {
            assert!(py.contains(&format!("class {}(ctypes.Structure):", m.class)));
            assert!(py.contains(&format!("return \"{}\"", m.type_name)));
        }
        assert_eq!(py.matches("class Header(").count(), 1, "nested types once");
    }
}
