"""One configuration system for every command of the four tools: draccus dataclasses
(`parse.CommandConfig`), shared sections (`sections`), one runner (`command`)."""
