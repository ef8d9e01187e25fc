//! Report sections and `REPORT.md`.

use std::path::{Path, PathBuf};

/// One line of the report's table: the write-up's number beside ours.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Row {
    pub quantity: String,
    pub writeup: String,
    pub ours: String,
    pub comment: String,
}

/// What one experiment adds to the report.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct Section {
    /// Short id (`imu`, `identify`, ...), also the file stem of its section.
    pub id: String,
    pub title: String,
    pub rows: Vec<Row>,
    /// Markdown body: what was run, the numbers, what they mean.
    pub text: String,
    /// Figures (PNG), relative to the report folder.
    pub figures: Vec<PathBuf>,
}

impl Section {
    pub fn new(id: &str, title: &str) -> Section {
        Section {
            id: id.into(),
            title: title.into(),
            ..Default::default()
        }
    }

    /// Adds a table row.
    pub fn row(&mut self, quantity: &str, writeup: &str, ours: String, comment: &str) {
        self.rows.push(Row {
            quantity: quantity.into(),
            writeup: writeup.into(),
            ours,
            comment: comment.into(),
        });
    }

    /// Prints the rows as a compact table to stdout.
    pub fn print(&self) {
        println!("== {} ({})", self.title, self.id);
        let w0 = self
            .rows
            .iter()
            .map(|r| r.quantity.chars().count())
            .max()
            .unwrap_or(8)
            .max(8);
        let w1 = self
            .rows
            .iter()
            .map(|r| r.writeup.chars().count())
            .max()
            .unwrap_or(8)
            .max(8);
        let w2 = self
            .rows
            .iter()
            .map(|r| r.ours.chars().count())
            .max()
            .unwrap_or(4)
            .max(4);
        println!(
            "{:<w0$}  {:<w1$}  {:<w2$}  comment",
            "quantity", "write-up", "ours"
        );
        for r in &self.rows {
            println!(
                "{:<w0$}  {:<w1$}  {:<w2$}  {}",
                r.quantity, r.writeup, r.ours, r.comment
            );
        }
        for f in &self.figures {
            println!("figure: {}", f.display());
        }
    }

    /// The section as Markdown (table, text, figures), figure paths relative to the report folder.
    pub fn markdown(&self, heading: &str) -> String {
        let mut s = format!("{heading} {}\n\n", self.title);
        s.push_str(&table(std::slice::from_ref(self), false));
        s.push('\n');
        if !self.text.is_empty() {
            s.push_str(self.text.trim_end());
            s.push_str("\n\n");
        }
        for f in &self.figures {
            let name = f
                .file_stem()
                .map(|x| x.to_string_lossy().into_owned())
                .unwrap_or_default();
            s.push_str(&format!("![{name}]({})\n\n", f.display()));
        }
        s
    }
}

fn cell(s: &str) -> String {
    s.replace('|', "\\|").replace('\n', " ")
}

/// One Markdown table over the rows of `sections` (with a section column when `with_section`).
pub fn table(sections: &[Section], with_section: bool) -> String {
    let mut s = String::new();
    if with_section {
        s.push_str("| phase | quantity | write-up | ours | comment |\n|---|---|---|---|---|\n");
    } else {
        s.push_str("| quantity | write-up | ours | comment |\n|---|---|---|---|\n");
    }
    for sec in sections {
        for r in &sec.rows {
            if with_section {
                s.push_str(&format!("| {} ", cell(&sec.id)));
            }
            s.push_str(&format!(
                "| {} | {} | {} | {} |\n",
                cell(&r.quantity),
                cell(&r.writeup),
                cell(&r.ours),
                cell(&r.comment)
            ));
        }
    }
    s
}

/// Writes `<out>/<id>.md` and `<out>/<id>.json`.
pub fn write_section(out: &Path, s: &Section) -> anyhow::Result<()> {
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join(format!("{}.md", s.id)), s.markdown("#"))?;
    std::fs::write(
        out.join(format!("{}.json", s.id)),
        serde_json::to_string_pretty(s)?,
    )?;
    Ok(())
}

/// The sections of one plant (a group of the report).
#[derive(Debug, Clone)]
pub struct Group {
    /// What the group ran on, e.g. "plant `course`".
    pub label: String,
    /// Folder of the group's figures, relative to the report folder ("" for the report's own).
    pub dir: PathBuf,
    pub sections: Vec<Section>,
}

/// Writes `<out>/REPORT.md`: per group one table over its sections (write-up's number | ours |
/// comment), then each section with its text and figures. Returns the path written.
/// `inputs`: the hash of the code and config it was measured with ([`crate::inputs`]).
pub fn write_report(out: &Path, groups: &[Group], inputs: &str) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(out)?;
    let mut s = String::from(
        "# Report: the write-up's experiments, rerun on our stack\n\n\
         Generated by `experiment all`. Every number in the `ours` column was measured by the \
         command of its phase on the plant; the write-up's numbers are quoted from its text.\n\n",
    );
    s.push_str(&format!("{}{inputs}\n\n", crate::inputs::PREFIX));
    for g in groups {
        s.push_str(&format!("## Summary: {}\n\n", g.label));
        s.push_str(&table(&g.sections, true));
        s.push('\n');
    }
    let mut missing = Vec::new();
    for g in groups {
        for sec in &g.sections {
            let mut sec = sec.clone();
            sec.title = format!("{} — {}", sec.title, g.label);
            sec.figures = sec.figures.iter().map(|f| g.dir.join(f)).collect();
            missing.extend(
                sec.figures
                    .iter()
                    .filter(|f| !out.join(f).exists())
                    .map(|f| f.display().to_string()),
            );
            s.push_str(&sec.markdown("##"));
        }
    }
    if !missing.is_empty() {
        anyhow::bail!(
            "report: figures missing from {}: {}",
            out.display(),
            missing.join(", ")
        );
    }
    let p = out.join("REPORT.md");
    std::fs::write(&p, s)?;
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn report_has_one_table_and_escapes_cells() {
        let dir = std::env::temp_dir().join(format!("report-test-{}", std::process::id()));
        let mut a = Section::new("imu", "IMU");
        a.row("gyro σ off", "0.0010 rad/s", "0.00101 rad/s".into(), "a|b");
        a.figures.push("imu_fig.png".into());
        std::fs::create_dir_all(&dir).unwrap();
        let group = |sections: Vec<Section>| Group {
            label: "plant `course`".into(),
            dir: PathBuf::new(),
            sections,
        };
        // a missing figure is an error
        assert!(write_report(&dir, &[group(vec![a.clone()])], "0").is_err());
        std::fs::write(dir.join("imu_fig.png"), b"x").unwrap();
        let mut b = Section::new("identify", "Identification");
        b.row("a", "-69.33", "-69.3".into(), "");
        write_section(&dir, &a).unwrap();
        let mut c = Section::new("hover", "Hover");
        c.row("endurance", "5 s", "600 s".into(), "");
        let other = Group {
            label: "plant `indoor`".into(),
            dir: "indoor".into(),
            sections: vec![c],
        };
        let p = write_report(&dir, &[group(vec![a, b]), other], "0123456789abcdef").unwrap();
        let text = std::fs::read_to_string(p).unwrap();
        assert_eq!(
            text.matches("| phase | quantity |").count(),
            2,
            "a table per group"
        );
        assert!(text.contains("## Summary: plant `indoor`"));
        assert!(text.contains("| imu | gyro σ off | 0.0010 rad/s | 0.00101 rad/s | a\\|b |"));
        assert!(text.contains("| identify | a | -69.33 | -69.3 |  |"));
        assert!(text.contains("![imu_fig](imu_fig.png)"));
        let j: Section =
            serde_json::from_str(&std::fs::read_to_string(dir.join("imu.json")).unwrap()).unwrap();
        assert_eq!(j.rows[0].ours, "0.00101 rad/s");
        std::fs::remove_dir_all(&dir).ok();
    }
}
