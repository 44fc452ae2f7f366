"""The README's table of log topics, generated from `ballpit.log.topics` so the two never drift."""

from ballpit.log import codec
from ballpit.log.topics import TOPICS


def topics_markdown() -> str:
    rows = ["| topic | value type | schema | what |", "|---|---|---|---|"]
    for spec in TOPICS:
        schema = codec.BY_TYPE[spec.value_type].schema_name
        rows.append(f"| `{spec.pattern}` | `{spec.value_type.__name__}` | `{schema}` | {spec.description} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(topics_markdown())
