site_name: vibctl
site_description: Torsional-vibration suppression controllers for hot strip rolling mills
docs_dir: docs
site_dir: site
theme:
  name: readthedocs
  navigation_depth: 3
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
  - fenced_code
  - attr_list
  - def_list
nav:
  - Home: index.md
  - Architecture: architecture.md
  - Getting started: getting-started.md
  - The model: model.md
  - Scenarios and metrics: scenarios-metrics.md
  - Field conditions: field-conditions.md
  - Output feedback under field conditions: output-feedback.md
  - Adding a controller: controllers.md
  - Tension channel: tension-channel.md
  - Your own mill: own-mill.md
  - Records: records.md
  - Field analysis of a record: analyze.md
  - Identification: identification.md
  - Exported controllers (C): export.md
  - Robustness studies: studies.md
  - Robustness over the uncertainty box: robustness.md
  - Pinning a design in tests: testing.md
  - CLI and file formats: cli.md
  - The CLI and JSON contract: contract.md
  - Targets: targets.md
  - Notebooks: notebooks.md
  - API reference: api.md
validation:
  nav:
    # docs/tension-channel.md is written separately; until it exists the nav entry must not fail --strict
    not_found: info
  links:
    not_found: warn
    anchors: warn
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            docstring_options:
              # subclasses forward *args/**kw to a documented base __init__
              warn_unknown_params: false
              # 'name : description' lines without a type are this repo's style for short entries
              warn_missing_types: false
            show_source: false
            members_order: source
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            merge_init_into_class: true
            show_signature_annotations: false
            separate_signature: true
