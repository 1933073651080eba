"""Study storage: SQLAlchemy models, migrations, repository functions and the Zenoh recorder."""
