"""The `intap` command line (ARCHITECTURE.md section 6): where the parts meet.

`cli.main` builds the one parser from every part's commands (imported by name, here and nowhere else) and
runs a command; `cli.system` holds the commands of the whole system (a service, `up`, `router`, `status`,
`echo`, `query`, `teach`) and the one place that imports a service lazily, by name, when it is run.
"""
