"""The PySide6 desktop application and the pina-studio command line."""
