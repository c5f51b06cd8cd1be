//! Line-oriented CSV text (waypoint files, marks files, trajectories): one record per line, read
//! by the `csv` crate, so a UTF-8 BOM, quoted fields (a name with a comma, a spreadsheet's quoted
//! header) and CRLF line ends are accepted, and every record keeps its 1-based line number for
//! the error messages. The one reader of such files for every crate (the logger's
//! `record::csv_lines`, the planner's waypoints).

/// The records of `text`, each with its 1-based line number and its fields, trimmed; blank
/// lines and, with `comment`, lines starting with it are skipped (a BOM before the first line
/// is dropped).
pub fn lines(
    text: &str,
    comment: Option<char>,
) -> impl Iterator<Item = (usize, Result<Vec<String>, csv::Error>)> + '_ {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let lines = text.lines().enumerate().map(|(n, l)| (n + 1, l.trim()));
    let kept =
        lines.filter(move |(_, l)| !l.is_empty() && comment.is_none_or(|c| !l.starts_with(c)));
    kept.map(|(n, line)| {
        let mut r = csv::ReaderBuilder::new()
            .has_headers(false)
            .flexible(true)
            .trim(csv::Trim::All)
            .from_reader(line.as_bytes());
        let fields = match r.records().next() {
            Some(rec) => rec.map(|r| r.iter().map(str::to_owned).collect()),
            None => Ok(Vec::new()),
        };
        (n, fields)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bom_quotes_crlf_comments_and_line_numbers() {
        // (A quote opens a quoted field only as its first character, as spreadsheets write it.)
        let text = "\u{feff}\"t_s\",\"alpha_deg\"\r\n\r\n# a comment\r\n0 ,\"1,5\"\r\n";
        let got: Vec<(usize, Vec<String>)> = lines(text, Some('#'))
            .map(|(n, r)| (n, r.unwrap()))
            .collect();
        assert_eq!(
            got,
            vec![
                (1, vec!["t_s".to_owned(), "alpha_deg".to_owned()]),
                (4, vec!["0".to_owned(), "1,5".to_owned()]),
            ]
        );
        // Without a comment character the comment line is a record.
        assert_eq!(lines(text, None).count(), 3);
    }
}
