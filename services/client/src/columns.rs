//! Text tables for the terminal: each column as wide as its widest cell.

/// `rows` (the first is the header) as lines of columns two spaces apart; the columns whose
/// index is in `right` are right-aligned (numbers), the others left-aligned.
pub fn render<R: AsRef<[String]>>(rows: &[R], right: &[usize]) -> String {
    let n = rows.iter().map(|r| r.as_ref().len()).max().unwrap_or(0);
    let mut w = vec![0usize; n];
    for r in rows {
        for (w, c) in w.iter_mut().zip(r.as_ref()) {
            *w = (*w).max(c.chars().count());
        }
    }
    let mut out = String::new();
    for r in rows {
        let cells: Vec<String> = r
            .as_ref()
            .iter()
            .zip(&w)
            .enumerate()
            .map(|(i, (c, &w))| {
                if right.contains(&i) {
                    format!("{c:>w$}")
                } else {
                    format!("{c:<w$}")
                }
            })
            .collect();
        out += cells.join("  ").trim_end();
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn columns_are_as_wide_as_their_widest_cell() {
        let rows = vec![
            vec!["stage".to_string(), "pid".into()],
            vec!["heightflow".into(), "7".into()],
        ];
        assert_eq!(
            super::render(&rows, &[1]),
            "stage       pid\nheightflow    7\n"
        );
    }
}
