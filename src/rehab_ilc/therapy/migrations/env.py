"""The Alembic environment of the patient record.

:class:`rehab_ilc.therapy.record.Record` runs the migrations on its own connection, inside a
transaction it holds (``config.attributes["connection"]``); without one (``alembic.command``
called with :func:`rehab_ilc.therapy.record.alembic_config`), a connection is opened here from
``sqlalchemy.url``. Either way the migrations of one command run in one transaction, which on
SQLite and PostgreSQL includes the DDL: a failed upgrade leaves the schema as it was.
"""

import sqlalchemy as sa
from alembic import context

from rehab_ilc.therapy.record import Base, open_engine

config = context.config


def _run(connection: sa.Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=Base.metadata,
        # SQLite alters a table by copying it: later revisions get that from op.batch_alter_table
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


if context.is_offline_mode():
    # SQL scripts for a database administrator to apply: alembic upgrade head --sql
    context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=Base.metadata, literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    shared = config.attributes.get("connection")
    if shared is not None:
        _run(shared)
    else:
        engine = open_engine(config.get_main_option("sqlalchemy.url") or "")
        try:
            with engine.begin() as connection:
                _run(connection)
        finally:
            engine.dispose()
