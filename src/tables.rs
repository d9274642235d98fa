//! Rows of text cells as CSV and as Markdown: the one place that quotes a CSV cell, for
//! `show`, `compare` and the report's tables.

/// RFC 4180 CSV: a cell holding a comma, a quote or a newline is quoted.
pub fn csv(rows: &[Vec<String>]) -> String {
    let quote = |s: &String| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.clone()
        }
    };
    rows.iter()
        .map(|r| r.iter().map(quote).collect::<Vec<_>>().join(",") + "\n")
        .collect()
}

/// A Markdown table whose first row is the header.
pub fn markdown(rows: &[Vec<String>]) -> String {
    let mut out = String::new();
    for (i, r) in rows.iter().enumerate() {
        out += &format!("| {} |\n", r.join(" | ").replace('\n', " "));
        if i == 0 {
            out += &format!("|{}\n", " --- |".repeat(r.len()));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn cells_that_need_it_are_quoted() {
        let rows = vec![vec!["a".to_string(), "b,c".into(), "say \"x\"".into()]];
        assert_eq!(super::csv(&rows), "a,\"b,c\",\"say \"\"x\"\"\"\n");
        assert_eq!(
            super::markdown(&rows),
            "| a | b,c | say \"x\" |\n| --- | --- | --- |\n"
        );
    }
}
