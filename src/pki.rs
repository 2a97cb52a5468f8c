//! `skysep pki`: the command-line face of `skysep_node::pki`.

use anyhow::Context;
use skysep_node::identity::{Identity, check_name};
use skysep_node::pki;

use crate::cli::{PkiCommand, PkiIssueArgs, PkiRole};

/// Runs one `skysep pki` command.
pub fn run(cmd: PkiCommand) -> anyhow::Result<()> {
    match cmd {
        PkiCommand::Init { out, days, force } => {
            pki::init(&out, days, force)?;
            println!("CA in {}", out.display());
        }
        PkiCommand::Issue(a) => {
            let id = identity(&a)?;
            let out = a
                .out
                .clone()
                .unwrap_or_else(|| a.ca.parent().unwrap_or(&a.ca).join(id.dir_name()));
            pki::issue(&a.ca, &id, &out, &a.dns, a.days)?;
            println!("{id} in {}", out.display());
        }
        PkiCommand::Dev {
            out,
            companies,
            actors,
            days,
        } => {
            let made = pki::dev(&out, &companies, &actors, days)?;
            if made.is_empty() {
                println!(
                    "{}: every identity already has its certificate",
                    out.display()
                );
            }
            for d in made {
                println!("made {}", d.display());
            }
        }
    }
    Ok(())
}

fn identity(a: &PkiIssueArgs) -> anyhow::Result<Identity> {
    let need = |v: &Option<String>, flag: &str| {
        v.clone()
            .with_context(|| format!("{flag}: required for role {:?}", a.role))
    };
    let id = match a.role {
        PkiRole::Coordinator => Identity::Coordinator,
        PkiRole::Learner => {
            let c = need(&a.company, "--company")?;
            check_name("company", &c).context("--company")?;
            Identity::learner(&c)
        }
        PkiRole::Actor => {
            let i = need(&a.id, "--id")?;
            check_name("actor", &i).context("--id")?;
            Identity::actor(&i)
        }
        PkiRole::Operator => {
            let n = need(&a.id, "--id")?;
            check_name("operator", &n).context("--id")?;
            if let Some(c) = &a.company {
                check_name("company", c).context("--company")?;
            }
            Identity::Operator {
                company: a.company.clone(),
                name: n,
            }
        }
    };
    Ok(id)
}
