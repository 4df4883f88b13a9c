//! The documentation stays true to the binaries and to itself.
//!
//! Every `omt-sim`, `omt-learner` and `omt-actor` command in README.md and docs/**/*.md (fenced shell
//! blocks, tagged `sh`, `bash`, `shell` or `console`, line by line, and inline code spans) is parsed with the binary's own clap definition, without
//! running it; a wrong flag, subcommand or value fails with the file, the line and clap's error. Inline
//! spans may name a command without its required arguments (`omt-learner train` in prose), fenced
//! blocks must be whole command lines. A second test keeps the project's files free of what a user who
//! clones the repository cannot follow: paths outside the repository, and text that narrates how the
//! project was developed instead of saying what it does. Rust snippets in the docs are marked as
//! outlines (`rust,ignore`): they are not compiled.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use clap::error::ErrorKind;
use clap::Parser;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The repository's own files: everything but build output, the Python environment, local data and
/// runs, and vendored third-party code.
fn project_files(dir: &Path, out: &mut Vec<PathBuf>) {
    const SKIP: [&str; 7] = [".git", "target", ".venv", "vendor", "data", "runs", "__pycache__"];
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if path.is_dir() {
            if !SKIP.contains(&name.as_str()) {
                project_files(&path, out);
            }
        } else {
            out.push(path);
        }
    }
}

fn relative(path: &Path) -> String {
    path.strip_prefix(repo()).unwrap_or(path).display().to_string()
}

fn markdown_files() -> Vec<PathBuf> {
    let mut all = Vec::new();
    project_files(&repo().join("docs"), &mut all);
    let mut md: Vec<PathBuf> = all.into_iter().filter(|p| p.extension().is_some_and(|e| e == "md")).collect();
    md.push(repo().join("README.md"));
    md.push(repo().join("python/README.md"));
    md.sort();
    md
}

/// A command found in a document: where it is, whether it is a whole command line, and its words.
struct Found {
    line: usize,
    whole: bool,
    text: String,
}

/// Splits a shell line into words, honouring single and double quotes and backslash escapes.
fn words(line: &str) -> Vec<String> {
    let (mut out, mut cur, mut quote, mut escaped, mut any) = (Vec::new(), String::new(), None, false, false);
    for c in line.chars() {
        if escaped {
            cur.push(c);
            escaped = false;
            continue;
        }
        match (quote, c) {
            (None, '\\') | (Some('"'), '\\') => escaped = true,
            (None, '\'' | '"') => {
                quote = Some(c);
                any = true;
            }
            (Some(q), c) if c == q => quote = None,
            (None, c) if c.is_whitespace() => {
                if any || !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
                any = false;
            }
            (_, c) => cur.push(c),
        }
    }
    if any || !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// The commands of one shell line: the pieces between `&&`, `||`, `;` and `|`, each without its leading
/// environment assignments and `nice` / `time` wrappers, that start with an omt binary.
fn commands_of_line(line: &str) -> Vec<String> {
    let code = match line.find(" #") {
        Some(i) => &line[..i],
        None if line.trim_start().starts_with('#') => "",
        None => line,
    };
    let mut out = Vec::new();
    for piece in code.split("&&").flat_map(|p| p.split("||")).flat_map(|p| p.split([';', '|'])) {
        let mut rest = piece.trim();
        loop {
            let first = rest.split_whitespace().next().unwrap_or("");
            let assignment = first.contains('=') && !first.starts_with('-');
            if assignment || first == "time" || first == "exec" {
                rest = rest[first.len()..].trim_start();
            } else if first == "nice" {
                rest = rest[first.len()..].trim_start();
                if let Some(r) = rest.strip_prefix("-n") {
                    let r = r.trim_start();
                    rest = r[r.split_whitespace().next().unwrap_or("").len()..].trim_start();
                }
            } else {
                break;
            }
        }
        if binary(rest.split_whitespace().next().unwrap_or("")).is_some() {
            out.push(rest.to_string());
        }
    }
    out
}

/// The omt binary a command word names (`omt-sim`, `target/release/omt-sim`, `$bin/omt-sim`, ...).
fn binary(word: &str) -> Option<&'static str> {
    let name = word.rsplit('/').next().unwrap_or(word);
    let prefix = &word[..word.len() - name.len()];
    let prefix_ok = prefix.is_empty()
        || prefix.ends_with("target/release/")
        || prefix == "$bin/"
        || prefix == "${bin}/"
        || prefix == "$BIN/"
        || prefix == "${BIN}/";
    ["omt-sim", "omt-learner", "omt-actor"].into_iter().find(|b| *b == name && prefix_ok)
}

/// Every command of a Markdown text: fenced shell blocks (with backslash continuations joined and
/// here-documents skipped) and inline code spans outside fences.
fn commands(text: &str) -> Vec<Found> {
    let mut out = Vec::new();
    let mut fence: Option<bool> = None; // Some(is_shell) inside a fence
    let mut heredoc: Option<String> = None;
    let mut pending: Option<(usize, String)> = None;
    for (i, raw) in text.lines().enumerate() {
        let n = i + 1;
        let trimmed = raw.trim_start();
        if let Some(rest) = trimmed.strip_prefix("```") {
            fence = match fence {
                Some(_) => None,
                None => Some(matches!(rest.trim(), "sh" | "bash" | "shell" | "console")),
            };
            pending = None;
            heredoc = None;
            continue;
        }
        match fence {
            Some(true) => {
                if let Some(end) = &heredoc {
                    if trimmed.trim() == end {
                        heredoc = None;
                    }
                    continue;
                }
                let (start, mut line) = match pending.take() {
                    Some((start, before)) => (start, before + " " + trimmed),
                    None => (n, raw.trim().trim_start_matches("$ ").to_string()),
                };
                if line.ends_with('\\') {
                    line.pop();
                    pending = Some((start, line));
                    continue;
                }
                if let Some(i) = line.find("<<") {
                    let marker = line[i + 2..].trim_start_matches('-').trim();
                    let marker = marker.split_whitespace().next().unwrap_or("").trim_matches(['\'', '"']);
                    heredoc = Some(marker.to_string());
                    line.truncate(i);
                }
                for text in commands_of_line(&line) {
                    out.push(Found { line: start, whole: true, text });
                }
            }
            Some(false) => {}
            None => {
                let mut rest = raw;
                while let Some(a) = rest.find('`') {
                    let after = &rest[a + 1..];
                    let Some(b) = after.find('`') else { break };
                    let span = &after[..b];
                    for text in commands_of_line(span) {
                        out.push(Found { line: n, whole: false, text });
                    }
                    rest = &after[b + 1..];
                }
            }
        }
    }
    out
}

/// A placeholder word of the docs (`N`, `FILE`, `ENDPOINT`, `<room>`) stands for a value the reader
/// supplies; it parses as `1`, which every numeric, path and string option accepts.
fn fill(word: &str) -> String {
    let placeholder = (!word.is_empty() && word.chars().all(|c| c.is_ascii_uppercase() || c == '_'))
        || (word.starts_with('<') && word.ends_with('>'));
    if placeholder {
        "1".into()
    } else {
        word.to_string()
    }
}

/// Parses one documented command with its binary's clap definition.
fn parse(text: &str) -> Result<(), clap::Error> {
    let mut args: Vec<String> = words(text).iter().filter(|w| *w != "...").map(|w| fill(w)).collect();
    let name = binary(&args[0]).unwrap();
    args[0] = name.to_string();
    let result = match name {
        "omt-sim" => omt_sim::cli::Cli::try_parse_from(&args).map(drop),
        "omt-learner" => omt_learner::cli::Cli::try_parse_from(&args).map(drop),
        _ => omt_actor::cli::Cli::try_parse_from(&args).map(drop),
    };
    match result {
        Err(e) if matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion) => Ok(()),
        other => other,
    }
}

/// The failures of one document: `file:line: command: clap's error`.
fn check_document(file: &str, text: &str) -> (usize, Vec<String>) {
    let mut failures = Vec::new();
    let found = commands(text);
    for f in &found {
        if let Err(e) = parse(&f.text) {
            let incomplete = matches!(
                e.kind(),
                ErrorKind::MissingRequiredArgument
                    | ErrorKind::MissingSubcommand
                    | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
            );
            // `omt-sim build --out` in prose names the flag: a missing value there is no error.
            let names_a_flag = e.kind() == ErrorKind::InvalidValue
                && words(&f.text).last().is_some_and(|w| w.starts_with("--"));
            if f.whole || !(incomplete || names_a_flag) {
                let first = e.to_string().lines().next().unwrap_or("").to_string();
                failures.push(format!("{file}:{}: `{}`: {first}", f.line, f.text));
            }
        }
    }
    (found.len(), failures)
}

#[test]
fn every_documented_command_parses() {
    let (mut total, mut failures) = (0, Vec::new());
    for path in markdown_files() {
        let (n, f) = check_document(&relative(&path), &std::fs::read_to_string(&path).unwrap());
        total += n;
        failures.extend(f);
    }
    assert!(total > 50, "only {total} commands found in the docs: is the extraction broken?");
    assert!(failures.is_empty(), "documented commands that the binaries refuse:\n{}", failures.join("\n"));
}

#[test]
fn the_extraction_finds_and_checks_commands() {
    let doc = "Run `omt-learner train` or `omt-sim render --bogus 1`.\n\n```sh\n# a comment\n\
               target/release/omt-sim map --scene FloorPlan1 \\\n  --target Lamp\n\
               cat > x.toml <<'EOF'\nomt-sim nonsense\nEOF\n\
               OMT_CUDA=1 $bin/omt-learner eval --model random --episodes N && echo done\n\
               omt-actor --config c.toml --no-such-flag\n```\n";
    let found = commands(doc);
    let lines: Vec<(usize, bool)> = found.iter().map(|f| (f.line, f.whole)).collect();
    assert_eq!(lines, vec![(1, false), (1, false), (5, true), (10, true), (11, true)]);
    let (_, failures) = check_document("x.md", doc);
    assert_eq!(failures.len(), 2, "{failures:?}");
    assert!(failures[0].starts_with("x.md:1: `omt-sim render --bogus 1`") && failures[0].contains("--bogus"));
    assert!(failures[1].starts_with("x.md:11: ") && failures[1].contains("--no-such-flag"), "{failures:?}");
}

/// The Rust fences of a Markdown text that are neither compiled nor marked as outlines, as
/// `file:line`. The docs' Rust snippets are outlines of the real calls (which the crates' own tests
/// exercise), so each says so with `rust,ignore`.
fn unmarked_rust(file: &str, text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut inside = false;
    for (i, line) in text.lines().enumerate() {
        if let Some(tag) = line.trim_start().strip_prefix("```") {
            if !inside && tag.trim() == "rust" {
                out.push(format!("{file}:{}: mark the snippet as an outline (```rust,ignore)", i + 1));
            }
            inside = !inside;
        }
    }
    out
}

#[test]
fn rust_snippets_in_docs_are_marked_as_outlines() {
    let mut found = Vec::new();
    for path in markdown_files() {
        found.extend(unmarked_rust(&relative(&path), &std::fs::read_to_string(&path).unwrap()));
    }
    assert!(found.is_empty(), "{}", found.join("\n"));
    assert_eq!(unmarked_rust("x.md", "```rust\nlet a = 1;\n```\n```rust,ignore\n```\n").len(), 1);
}

/// Phrases that narrate the project's development, or point where a clone cannot follow.
const FORBIDDEN: [&str; 15] = [
    "../shared",
    "reference.md",
    "docs/style",
    "design card",
    "the lead's",
    "the lead ",
    "other agents",
    "helper session",
    // ("this session" stays allowed: a Zenoh session is one.)
    "next session",
    "last session",
    "this round",
    "next round",
    "round of work",
    "rounds of work",
    "(the quick preset now)",
];

/// Text followed by a number that numbers the development: `issue 11`, `session 4`.
const NUMBERED: [&str; 3] = ["issue ", "issues ", "session "];

/// Month names of dated notes (`17 Dec`): dates belong to the dated records only.
const MONTHS: [&str; 12] =
    ["jan", "feb", "mar", "apr", "may", "jun", "jul", "aug", "sep", "oct", "nov", "dec"];

/// Where the dated records live (each study is dated once in its title), and the README's one measured
/// figure of the main job.
fn may_hold_dates(file: &str) -> bool {
    file.starts_with("docs/experiments/") || file.starts_with("docs/results/") || file == "README.md"
}

/// The narration and outside pointers of one file's text, as `file:line: phrase`.
fn narration(file: &str, text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let lower = line.to_lowercase();
        for p in FORBIDDEN {
            if lower.contains(p) {
                out.push(format!("{file}:{}: {p:?}", i + 1));
            }
        }
        for p in NUMBERED {
            for (at, _) in lower.match_indices(p) {
                let word_start = at == 0 || !lower.as_bytes()[at - 1].is_ascii_alphanumeric();
                if word_start && lower[at + p.len()..].starts_with(|c: char| c.is_ascii_digit()) {
                    out.push(format!(
                        "{file}:{}: {:?}",
                        i + 1,
                        &line[at..(at + p.len() + 2).min(line.len())]
                    ));
                }
            }
        }
        if !may_hold_dates(file) {
            let w: Vec<&str> = lower.split(|c: char| !c.is_ascii_alphanumeric()).collect();
            for pair in w.windows(2) {
                let day = pair[0].len() <= 2 && pair[0].parse::<u32>().is_ok_and(|d| (1..=31).contains(&d));
                if day && MONTHS.contains(&pair[1]) {
                    out.push(format!("{file}:{}: a date ({} {})", i + 1, pair[0], pair[1]));
                }
            }
        }
    }
    out
}

#[test]
fn no_file_narrates_its_development_or_points_outside() {
    let mut files = Vec::new();
    project_files(&repo(), &mut files);
    let mut found = Vec::new();
    for path in files {
        let file = relative(&path);
        // This test's own phrase list is the one place they may appear.
        if file == "tests/docs.rs" {
            continue;
        }
        if let Ok(text) = std::fs::read_to_string(&path) {
            found.extend(narration(&file, &text));
        }
    }
    assert!(
        found.is_empty(),
        "say what omt does and why, in the repository's own pages (docs/paper.md for the paper's facts); \
         dated studies go to docs/experiments/:\n{}",
        found.join("\n")
    );
}

#[test]
fn the_narration_check_catches_each_kind() {
    let text = "see ../shared/REFERENCE.md\nas in issue 11\nZenoh sessions reconnect\nsince 17 Dec\n";
    let found = narration("docs/x.md", text);
    assert_eq!(found.len(), 4, "{found:?}");
    assert!(found[0].starts_with("docs/x.md:1:") && found[1].starts_with("docs/x.md:1:"));
    assert!(found[2].starts_with("docs/x.md:2:") && found[3].starts_with("docs/x.md:4:"));
    assert!(narration("docs/experiments/x.md", "since 17 Dec\n").is_empty());
}
