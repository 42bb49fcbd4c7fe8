"""Workflow configuration: schema validation of ``config.yaml`` and ``subjects.tsv``.

Used by the Snakefile (with ``snakemake.utils.validate``, which also fills schema
defaults) and by the tests. Each failure is one message naming the file, the
field and what was expected.
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml

from .errors import InputError

NUMERIC_SUBJECT_FIELDS = ("mass_kg", "height_m")


def _load_schema(schema_path) -> dict:
    return yaml.safe_load(Path(schema_path).read_text())


def _describe_alternative(schema) -> str:
    """One alternative of an ``anyOf``/``oneOf`` in words ("0", "an integer in [500, 2000000]")."""
    if not isinstance(schema, dict):
        return str(schema)
    if "const" in schema:
        return repr(schema["const"])
    if "enum" in schema:
        return "one of " + ", ".join(map(repr, schema["enum"]))
    kind = schema.get("type")
    words = {"integer": "an integer", "number": "a number", "string": "text", "boolean": "true or false",
             "array": "a list", "object": "a mapping", "null": "null"}
    text = " or ".join(words.get(k, str(k)) for k in (kind if isinstance(kind, list) else [kind])) if kind else "a value"
    values = schema.get("additionalProperties")
    if kind == "object" and isinstance(values, dict) and "enum" in values:
        text += " with values " + ", ".join(map(repr, values["enum"]))
    low, high = schema.get("minimum"), schema.get("maximum")
    if low is not None and high is not None:
        text += f" in [{low}, {high}]"
    elif low is not None:
        text += f" >= {low}"
    elif high is not None:
        text += f" <= {high}"
    for key, op in (("exclusiveMinimum", ">"), ("exclusiveMaximum", "<")):
        if key in schema:
            text += f" {op} {schema[key]}"
    return text


def _describe(error) -> tuple[str, str, str]:
    """Field path, expectation and found value of a jsonschema error, in words."""
    field = ".".join(str(p) for p in error.absolute_path) or "(top level)"
    validator = error.validator
    value = error.validator_value
    if validator == "required":
        missing = error.message.split("'")[1] if "'" in error.message else error.message
        field = f"{field}.{missing}" if field != "(top level)" else missing
        return field, "a value (required field)", "missing"
    if validator == "additionalProperties":
        return field, "only known fields (see the schema)", error.message
    expected = {
        "type": f"type {value}", "enum": f"one of {value}", "minimum": f">= {value}",
        "maximum": f"<= {value}", "exclusiveMinimum": f"> {value}", "exclusiveMaximum": f"< {value}",
        "pattern": f"text matching {value}", "minLength": f"at least {value} character(s)",
    }.get(validator, f"{validator} {value}")
    if validator in ("anyOf", "oneOf") and isinstance(value, list):
        expected = " or ".join(_describe_alternative(alternative) for alternative in value)
    description = error.schema.get("description") if isinstance(error.schema, dict) else None
    if description:
        expected += f" ({description})"
    return field, expected, repr(error.instance)


def check_against_schema(instance: dict, schema_path, source, prefix: str = "", schema: dict | None = None) -> None:
    """Raise :class:`InputError` for the first (best) schema violation of ``instance`` (against
    the schema file ``schema_path``, or ``schema`` when given)."""
    import jsonschema

    schema = _load_schema(schema_path) if schema is None else schema
    validator = jsonschema.Draft202012Validator(schema)
    error = jsonschema.exceptions.best_match(validator.iter_errors(instance))
    if error is not None:
        field, expected, found = _describe(error)
        raise InputError(source, prefix + field, expected, found)


#: the workflow's config schema, beside the package in the repository (an editable install)
WORKFLOW_CONFIG_SCHEMA = Path(__file__).resolve().parents[2] / "config" / "schemas" / "config.schema.yaml"
#: sections of a command's ``--config`` file that the workflow's schema does not describe: the
#: ``kneeflow knee`` commands' (checked by the stage when they run)
COMMAND_ONLY_SECTIONS = ("knee", "knee_assembly")


def check_command_config(config: dict, source, schema_path=WORKFLOW_CONFIG_SCHEMA) -> None:
    """A command's ``--config`` (e.g. a copy of the workflow's ``config.yaml``, or just the
    section one command reads): every section the workflow's schema describes must satisfy it
    (types, ranges, known keys), the top level's required fields are not asked for, and any other
    section must be one of :data:`COMMAND_ONLY_SECTIONS`. One InputError naming ``source`` and
    the field. Without the schema file (a non-editable install) nothing is checked here; the
    stages still check what they read."""
    schema_path = Path(schema_path)
    if not schema_path.is_file():
        return
    schema = dict(_load_schema(schema_path))
    schema.pop("required", None)
    schema["properties"] = {**schema.get("properties", {}), **{k: {"type": "object"} for k in COMMAND_ONLY_SECTIONS}}
    check_against_schema(config, schema_path, source, schema=schema)


def validate_config(config: dict, schema_path, source="config") -> dict:
    """Validate the workflow config (clear message), then fill schema defaults via snakemake."""
    check_against_schema(config, schema_path, source)
    try:
        from snakemake.utils import validate
    except ImportError:  # used outside Snakemake
        return config
    validate(config, str(schema_path), set_default=True)
    return config


def load_subjects(table_path, schema_path, base_dir=None) -> dict[str, dict]:
    """Read ``subjects.tsv`` into {subject_id: row}; empty cells are absent fields."""
    import pandas as pd

    table_path = Path(table_path)
    if not table_path.is_file():
        raise InputError(table_path, "subjects", "an existing subject table (TSV)", "no such file")
    frame = pd.read_csv(table_path, sep="\t", dtype=str, keep_default_na=False, comment="#")
    if "subject_id" not in frame.columns:
        raise InputError(table_path, "header", "a 'subject_id' column (tab-separated)",
                         ", ".join(frame.columns))
    subjects: dict[str, dict] = {}
    for index, record in enumerate(frame.to_dict("records"), start=2):
        row = {k: v.strip() for k, v in record.items() if isinstance(v, str) and v.strip()}
        label = f"row {index} ('{row.get('subject_id', '?')}')."
        for name in NUMERIC_SUBJECT_FIELDS:
            if name in row:
                try:
                    row[name] = float(row[name])
                except ValueError:
                    raise InputError(table_path, label + name, "a number", repr(row[name])) from None
        check_against_schema(row, schema_path, table_path, prefix=label)
        if row["subject_id"] in subjects:
            raise InputError(table_path, label + "subject_id", "unique subject ids",
                             f"'{row['subject_id']}' twice")
        if ("labels" in row) != ("label_table" in row):
            raise InputError(table_path, label + "label_table",
                             "labels and label_table given together", "only one of them")
        subjects[row["subject_id"]] = row
    if not subjects:
        raise InputError(table_path, "rows", "at least one subject", "none")
    return subjects


def select_subjects(subjects: dict[str, dict], requested, source="config") -> list[str]:
    """The subject ids to run; an id not in the table is an error naming it."""
    if not requested:
        return list(subjects)
    unknown = [s for s in requested if s not in subjects]
    if unknown:
        raise InputError(source, "run_subjects", "subject ids from the subject table: " + ", ".join(subjects),
                         ", ".join(unknown))
    return list(requested)


def resolve(path: str | None, base_dir) -> str | None:
    """A subject-table path relative to the workflow directory (absolute paths kept)."""
    if not path:
        return None
    return path if os.path.isabs(path) else str(Path(base_dir) / path) if base_dir else path


def load_trials(table_path, schema_path, subjects: dict[str, dict]) -> dict[tuple[str, str], dict]:
    """Read the trial table into {(subject_id, trial): row}; a missing or empty table means no trials."""
    import pandas as pd

    table_path = Path(table_path)
    if not table_path.is_file():
        return {}
    frame = pd.read_csv(table_path, sep="\t", dtype=str, keep_default_na=False, comment="#")
    trials: dict[tuple[str, str], dict] = {}
    for index, record in enumerate(frame.to_dict("records"), start=2):
        row = {k: v.strip() for k, v in record.items() if isinstance(v, str) and v.strip()}
        label = f"row {index} ('{row.get('subject_id', '?')}/{row.get('trial', '?')}')."
        check_against_schema(row, schema_path, table_path, prefix=label)
        if row["subject_id"] not in subjects:
            raise InputError(table_path, label + "subject_id", "a subject of the subject table: " + ", ".join(subjects),
                             repr(row["subject_id"]))
        if ("grf" in row) != ("external_loads" in row):
            raise InputError(table_path, label + "external_loads", "grf and external_loads given together",
                             "only one of them")
        key = (row["subject_id"], row["trial"])
        if key in trials:
            raise InputError(table_path, label + "trial", "unique trial names per subject", f"'{row['trial']}' twice")
        trials[key] = row
    return trials
