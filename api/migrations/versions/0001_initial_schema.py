"""initial schema

Revision ID: 0001
Revises: 
Create Date: 2026-12-12

One step a table, parents first; the columns every table repeats (its id, a reference to a parent,
the creation time) are made by the helpers below, and each table's indexes by :data:`TABLES`.
"""
from alembic import op
import sqlalchemy as sa


revision = '0001'
down_revision = None
branch_labels = None
depends_on = None


def _id() -> sa.Column:
    return sa.Column('id', sa.String(length=32), nullable=False)


def _ref(column: str) -> sa.Column:
    """A column holding a parent's id."""
    return sa.Column(column, sa.String(length=32), nullable=False)


def _created() -> sa.Column:
    return sa.Column('created_at', sa.DateTime(timezone=True), nullable=False)


def _cascade(column: str, parent: str) -> sa.ForeignKeyConstraint:
    """``column`` references ``parent.id``; the row goes with its parent."""
    return sa.ForeignKeyConstraint([column], [f'{parent}.id'], ondelete='CASCADE')


def _index(table: str, *columns: str) -> None:
    with op.batch_alter_table(table, schema=None) as batch_op:
        for column in columns:
            batch_op.create_index(batch_op.f(f'ix_{table}_{column}'), [column], unique=False)


def _drop(table: str, *indexed: str) -> None:
    with op.batch_alter_table(table, schema=None) as batch_op:
        for column in indexed:
            batch_op.drop_index(batch_op.f(f'ix_{table}_{column}'))
    op.drop_table(table)


def _institutions() -> None:
    op.create_table('institutions',
    _id(),
    sa.Column('name', sa.String(length=200), nullable=False),
    _created(),
    sa.PrimaryKeyConstraint('id'),
    sa.UniqueConstraint('name')
    )


def _api_keys() -> None:
    op.create_table('api_keys',
    _id(),
    _ref('institution_id'),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('prefix', sa.String(length=16), nullable=False),
    sa.Column('key_hash', sa.String(length=64), nullable=False),
    _created(),
    sa.Column('revoked_at', sa.DateTime(timezone=True), nullable=True),
    _cascade('institution_id', 'institutions'),
    sa.PrimaryKeyConstraint('id'),
    sa.UniqueConstraint('prefix')
    )


def _campaigns() -> None:
    op.create_table('campaigns',
    _id(),
    _ref('institution_id'),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('capture_type', sa.String(length=64), nullable=False),
    _created(),
    _cascade('institution_id', 'institutions'),
    sa.PrimaryKeyConstraint('id')
    )


def _jobs() -> None:
    op.create_table('jobs',
    _id(),
    _ref('institution_id'),
    _ref('campaign_id'),
    sa.Column('status', sa.String(length=16), nullable=False),
    sa.Column('params', sa.JSON(), nullable=False),
    sa.Column('export', sa.Integer(), nullable=False),
    sa.Column('callback_url', sa.String(length=2000), nullable=True),
    sa.Column('callback_state', sa.String(length=200), nullable=True),
    sa.Column('progress', sa.Float(), nullable=False),
    sa.Column('step', sa.String(length=200), nullable=False),
    sa.Column('steps_done', sa.JSON(), nullable=False),
    sa.Column('attempts', sa.Integer(), nullable=False),
    sa.Column('cancel_requested', sa.Integer(), nullable=False),
    sa.Column('owner', sa.String(length=64), nullable=True),
    sa.Column('heartbeat_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('error', sa.Text(), nullable=True),
    sa.Column('result_path', sa.String(length=2000), nullable=True),
    _created(),
    sa.Column('started_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    _cascade('campaign_id', 'campaigns'),
    _cascade('institution_id', 'institutions'),
    sa.PrimaryKeyConstraint('id')
    )


def _tiles() -> None:
    op.create_table('tiles',
    _id(),
    _ref('campaign_id'),
    sa.Column('name', sa.String(length=64), nullable=False),
    sa.Column('position', sa.JSON(), nullable=True),
    sa.Column('rotation', sa.Float(), nullable=True),
    _created(),
    _cascade('campaign_id', 'campaigns'),
    sa.PrimaryKeyConstraint('id'),
    sa.UniqueConstraint('campaign_id', 'name')
    )


def _files() -> None:
    op.create_table('files',
    _id(),
    _ref('tile_id'),
    sa.Column('name', sa.String(length=255), nullable=False),
    sa.Column('size', sa.BigInteger(), nullable=False),
    sa.Column('sha256', sa.String(length=64), nullable=False),
    _created(),
    _cascade('tile_id', 'tiles'),
    sa.PrimaryKeyConstraint('id'),
    sa.UniqueConstraint('tile_id', 'name')
    )


def _job_logs() -> None:
    op.create_table('job_logs',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    _ref('job_id'),
    sa.Column('at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('level', sa.String(length=16), nullable=False),
    sa.Column('message', sa.Text(), nullable=False),
    _cascade('job_id', 'jobs'),
    sa.PrimaryKeyConstraint('id')
    )


def _uploads() -> None:
    op.create_table('uploads',
    _id(),
    _ref('institution_id'),
    _ref('tile_id'),
    sa.Column('filename', sa.String(length=255), nullable=False),
    sa.Column('length', sa.BigInteger(), nullable=False),
    sa.Column('offset', sa.BigInteger(), nullable=False),
    sa.Column('sha256', sa.String(length=64), nullable=True),
    sa.Column('archive', sa.Integer(), nullable=False),
    sa.Column('completed_at', sa.DateTime(timezone=True), nullable=True),
    _created(),
    _cascade('institution_id', 'institutions'),
    _cascade('tile_id', 'tiles'),
    sa.PrimaryKeyConstraint('id')
    )


#: (table, its step, its indexed columns), parents before children
TABLES = (
    ('institutions', _institutions, ()),
    ('api_keys', _api_keys, ('institution_id',)),
    ('campaigns', _campaigns, ('institution_id',)),
    ('jobs', _jobs, ('campaign_id', 'institution_id', 'status')),
    ('tiles', _tiles, ('campaign_id',)),
    ('files', _files, ('tile_id',)),
    ('job_logs', _job_logs, ('job_id',)),
    ('uploads', _uploads, ('institution_id', 'tile_id')),
)


def upgrade() -> None:
    for table, step, indexed in TABLES:
        step()
        if indexed:
            _index(table, *indexed)


def downgrade() -> None:
    for table, _, indexed in reversed(TABLES):
        _drop(table, *reversed(indexed))
