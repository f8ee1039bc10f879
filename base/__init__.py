"""The foundation every package of fdi stands on: the scenario model and loader, the service shell, the trace."""
